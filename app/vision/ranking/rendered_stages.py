"""The ranking's two stages that render views (`app.vision.ranking.localize`): the blend with the
rendered view's score (stage c) and the heading verification by rendered views (stage f).

A view is rendered from the panorama at the resolution of its feature band and described
exactly like the query (`app.vision.rendered_views`), then compared with the RAW query descriptor.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from app.vision import heading
from app.vision.pooling import Pooling
from app.vision.query import QueryFeatures
from app.vision.ranking.candidates import RankOptions, WorkingCandidate
from app.vision.rendered_views import cosine_to, describe_views, render_views
from app.vision.windows import WindowSet

if TYPE_CHECKING:  # a type only: the backbones load torch
    from app.vision.backbones.base import Backbone


@dataclass(frozen=True)
class Renderer:
    """What the rendering stages need to describe a view like the query."""

    backbone: Backbone
    pooling: Pooling
    pano_width_px: int
    query: QueryFeatures

    def scores(self, items: Sequence[tuple[np.ndarray, float, float]]) -> np.ndarray:
        """Rendered-view cosines for ``[(pano_image, yaw_deg, fov_deg), ...]``, one CNN call."""
        if not items:
            return np.zeros(0, np.float32)
        views = np.concatenate(
            [
                render_views(img, [yaw], fov, self.pano_width_px, self.query.size_px)
                for img, yaw, fov in items
            ]
        )
        return cosine_to(self.query.descriptor, describe_views(views, self.backbone, self.pooling))


def blend_stage(
    work: list[WorkingCandidate], renderer: Renderer, options: RankOptions
) -> list[WorkingCandidate]:
    """Stage c: blend the score with the rendered view's at the current yaw (top ``rerank_k``)."""
    b = options.rerank_blend
    chosen = [w for w in work[: options.rerank_k] if not w.verified and w.image() is not None]
    rendered = renderer.scores([(w.image(), w.yaw_deg, w.fov_deg) for w in chosen])
    for w, r in zip(chosen, rendered):
        w.stages["rendered"] = float(r)
        w.cnn_score = (1.0 - b) * w.cnn_score + b * float(r)
        if not w.verified:
            w.score = w.cnn_score
    top = sorted(work[: options.rerank_k], key=lambda w: -w.score)
    return top + work[options.rerank_k :]


def _window_spacing_deg(windows: WindowSet, fov_deg: float) -> float:
    """Yaw spacing (degrees) of the windows of ``fov_deg``: the stride, in degrees."""
    yaws = np.sort(windows.yaw_deg[windows.fov_deg == fov_deg])
    if len(yaws) < 2:
        return 0.0
    return float(np.median(np.diff(yaws)))


def heading_candidates(w: WorkingCandidate, options: RankOptions) -> list[float]:
    """Current yaw first, then other distinct window headings, at most ``heading_verify_candidates``."""
    yaws = [w.yaw_deg]
    others = heading.candidate_yaws(
        w.scores, w.candidate.windows, n=options.heading_verify_candidates + 1, min_sep_deg=options.min_sep_deg
    )
    for est in others:
        if len(yaws) >= options.heading_verify_candidates:
            break
        if np.all(heading.angular_distance_deg(est.yaw_deg, yaws) >= options.min_sep_deg):
            yaws.append(est.yaw_deg)
    return yaws


def refine_by_rendering(
    image: np.ndarray,
    yaw_deg: float,
    score: float,
    half_deg: float,
    fov_deg: float,
    renderer: Renderer,
    options: RankOptions,
) -> tuple[float, float]:
    """Refine a verified heading: render at ``yaw ± half_deg``; while a side scores higher,
    step that way by ``half_deg`` (at most ``refine_max_steps`` times, one render each, since a
    window's yaw can be off by more than half a stride); then put the heading at the vertex of
    the parabola through the last three scores; with ``refine_fine`` once more at a quarter
    stride. Returns ``(yaw_deg, offset from yaw_deg)``."""
    s_left, s_right = (float(v) for v in renderer.scores(
        [(image, yaw_deg - half_deg, fov_deg), (image, yaw_deg + half_deg, fov_deg)]
    ))
    centre, s_centre = yaw_deg, score
    for _ in range(options.refine_max_steps):
        if s_right > s_centre and s_right >= s_left:
            centre, s_left, s_centre = centre + half_deg, s_centre, s_right
            s_right = float(renderer.scores([(image, centre + half_deg, fov_deg)])[0])
        elif s_left > s_centre:
            centre, s_right, s_centre = centre - half_deg, s_centre, s_left
            s_left = float(renderer.scores([(image, centre - half_deg, fov_deg)])[0])
        else:
            break
    vertex = heading.parabola_vertex(half_deg, s_left, s_centre, half_deg, s_right)
    offset = float(np.clip(vertex, -half_deg, half_deg)) if vertex is not None else 0.0
    yaw = centre + offset
    if options.refine_fine:
        # A CNN of stride s is not shift-invariant below a cell: the score curve ripples, so
        # a parabola over ± half a stride is only approximate; one more at a quarter stride.
        quarter = half_deg / 2
        s_left, s_centre, s_right = (float(v) for v in renderer.scores(
            [(image, yaw - quarter, fov_deg), (image, yaw, fov_deg), (image, yaw + quarter, fov_deg)]
        ))
        vertex = heading.parabola_vertex(quarter, s_left, s_centre, quarter, s_right)
        if vertex is not None:
            yaw += float(np.clip(vertex, -quarter, quarter))
    return float(heading.wrap_deg(yaw)), float(heading.wrap_deg(yaw - yaw_deg))


def verify_heading(w: WorkingCandidate, renderer: Renderer, options: RankOptions) -> None:
    """Choose ``w``'s heading among its distinct candidates by rendered views, then refine it
    by rendering at ± half the window spacing (parabola through the three scores).

    The heading margin becomes the margin of the winner's rendered score over the best other
    candidate heading's (0 when there was only one candidate).
    """
    image = w.image()
    if image is None:
        return
    yaws = heading_candidates(w, options)
    scores = renderer.scores([(image, y, w.fov_deg) for y in yaws])
    best = int(np.argmax(scores))
    winner, s0 = yaws[best], float(scores[best])
    others = np.delete(scores, best)
    w.stages["heading_verify"] = s0
    w.stages["heading_verify_margin"] = s0 - float(others.max()) if len(others) else 0.0
    w.stages["heading_verify_choice"] = float(best)
    half = 0.5 * _window_spacing_deg(w.candidate.windows, w.fov_deg)
    yaw = winner
    if half > 0:
        yaw, _ = refine_by_rendering(image, winner, s0, half, w.fov_deg, renderer, options)
    w.stages["refine_offset_deg"] = float(heading.wrap_deg(yaw - winner))
    w.yaw_deg = yaw
    w.heading_margin = w.stages["heading_verify_margin"]


def heading_verify_stage(
    work: list[WorkingCandidate], renderer: Renderer, options: RankOptions
) -> list[WorkingCandidate]:
    """Stage f: verify and refine the heading of the top ``heading_verify_results``."""
    for w in work[: options.heading_verify_results]:
        if not w.verified:  # the fitted geometry's heading is finer than rendered views'
            verify_heading(w, renderer, options)
    return work
