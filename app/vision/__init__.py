"""The pure computer-vision core: arrays and images in, arrays out.

No web, database or FAISS imports anywhere below this package, and nothing from `app` but
`app.exceptions` and `app.common`. The parts: `backbones/` and `pooling` (the CNN and its
poolings), `sliding`, `windows`, `panorama` (a panorama's windows), `query` (a photo's
descriptor), `imageio`, `projection`, `heading`, `rendered_views`, `whitening`; `local/` (local
features and geometric verification) and `ranking/` (the ranking pipeline,
`ranking.localize.rank_candidates`).

Conventions, written once:

- Images are ``H x W x 3`` ``uint8`` RGB numpy arrays.
- Equirectangular panorama: pixel column ``x`` (centre at ``x + 0.5``) of ``W`` looks at
  ``yaw_deg = (x + 0.5) / W * 360 - 180``: yaw 0 is the panorama's centre column, positive yaw
  turns right (clockwise seen from above). Row ``y`` of ``H`` looks at
  ``pitch_deg = 90 - (y + 0.5) / H * 180`` (positive up). Feature-map cells follow the same rule.
- Compass heading: ``heading_deg = (pano_heading_deg + yaw_deg) mod 360``, 0 = north,
  clockwise, where ``pano_heading_deg`` is the compass heading of the panorama's centre column
  (0 when unknown).
"""
