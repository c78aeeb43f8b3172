"""All routers, gathered once (``app.main`` includes ``api_router``)."""

from fastapi import APIRouter

from app.api.routes import health, page_config, panoramas, query, stats, views

api_router = APIRouter()
api_router.include_router(panoramas.router)
api_router.include_router(views.router)
api_router.include_router(query.router)
api_router.include_router(health.router)
api_router.include_router(page_config.router)
api_router.include_router(stats.router)
