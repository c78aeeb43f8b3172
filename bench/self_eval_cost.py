"""Benchmark (not a test): what ``panoloc eval self`` costs on a database of N panoramas.

Seeds N READY panoramas whose descriptors are synthetic (one real extraction by the default
model, perturbed per panorama; the seeding helper of the reliability tests, with the real
local features of the shared cc0-panoramas as `bench/query_at_scale.py` does) on a grid
``--spacing-deg`` apart, captured on two dates in a checkerboard (so that every kind has
crops), then runs ``panoloc eval self`` on it in a subprocess (its defaults: 200 held-out
panoramas, 2 crops per width, one thread, ``--nice``) and prints its wall and CPU time. The
crops all come from the one shared image of the seeded panoramas: the accuracy numbers mean
nothing here, the cost is the point.

    python bench/self_eval_cost.py --panoramas 400
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--panoramas", type=int, default=400)
    parser.add_argument("--spacing-deg", type=float, default=0.0001,
                        help="grid step (degrees; 0.0001 = 11 m north, 7.6 m east at 47 N)")
    parser.add_argument("--data-dir", type=Path, default=None, help="reuse a seeded directory")
    parser.add_argument("--nice", type=int, default=10)
    args, extra = parser.parse_known_args(argv)

    from sqlalchemy.orm import Session

    from app.core.config import Settings
    from app.core.db import get_engine
    from app.models import Panorama
    from query_at_scale import (
        _local_features,  # bench/ is on the path (this script's folder)
    )
    from tests.support import seed_synthetic_panoramas

    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="panoloc-selfeval-"))
    settings = Settings(_env_file=None, data_dir=data_dir)
    if not (data_dir / "panoloc.db").exists():
        t0 = time.perf_counter()
        ids = seed_synthetic_panoramas(settings, args.panoramas, spacing_deg=args.spacing_deg,
                                       local_features=_local_features("real"))
        side = max(1, int(args.panoramas ** 0.5 + 0.999999))
        with Session(get_engine(settings)) as session:
            for i, pid in enumerate(ids):
                odd = ((i // side) + (i % side)) % 2
                session.get(Panorama, pid).captured_at = dt.date(2020 + odd, 6, 1)
            session.commit()
        print(f"seeded {args.panoramas} panoramas in {time.perf_counter() - t0:.0f} s ({data_dir})")

    env = {**os.environ, "PANOLOC_DATA_DIR": str(data_dir), "OMP_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "app.cli", "eval", "self", "--no-progress",
                    "--nice", str(args.nice), *extra], cwd=REPO, env=env, check=True)
    wall_s = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    print(f"panoloc eval self: {wall_s:.1f} s wall, {cpu_s:.1f} s CPU (model load and index "
          f"included), peak RSS {after.ru_maxrss / 1024:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
