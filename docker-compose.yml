# docker compose up                     API on 127.0.0.1:8000 + one ingestion worker (SQLite on the shared volume)
# docker compose up --scale worker=3    several workers (they claim jobs atomically)
# docker compose --profile postgres up  the same plus PostgreSQL 16; put in `.env` (untracked):
#     POSTGRES_PASSWORD=<choose one>
#     DATABASE_URL=postgresql+psycopg://panoloc:<the same password>@postgres:5432/panoloc
#
# No secret lives in this file or in the image: PANOLOC_API_KEY, POSTGRES_PASSWORD and
# DATABASE_URL come from your environment or the optional `.env` next to this file.
# (Compose interpolates every service, active profile or not, so a `${VAR:?}` here would
# break plain `docker compose up`; postgres itself refuses to start without a password.)

x-panoloc: &panoloc
  build: .
  image: panoloc:latest
  env_file:
    - path: .env
      required: false
  environment:
    PANOLOC_DATA_DIR: /data
    # Empty = the SQLite default in /data.
    DATABASE_URL: ${DATABASE_URL:-}
  volumes:
    - panoloc-data:/data
  depends_on:
    postgres:
      condition: service_healthy
      required: false
  restart: unless-stopped

services:
  api:
    <<: *panoloc
    command: ["panoloc", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "127.0.0.1:8000:8000"

  worker:
    <<: *panoloc
    command: ["panoloc", "worker"]
    # The image's healthcheck probes the API port, which a worker does not serve.
    healthcheck:
      disable: true

  postgres:
    image: postgres:16
    profiles: ["postgres"]
    environment:
      POSTGRES_USER: panoloc
      POSTGRES_DB: panoloc
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-}
    volumes:
      - panoloc-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U panoloc -d panoloc"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

volumes:
  panoloc-data:
  panoloc-pg:
