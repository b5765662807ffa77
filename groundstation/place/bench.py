"""Figures of place recognition: python -m groundstation.place.bench [--images 1000,10000]

- quantisation: the shipped vocabulary on the features of rendered views (per image);
- the index: add and query time at each database size (synthetic bags of words with the
  vocabulary's own word frequencies; the SQL ranking beside the in-memory one);
- verification: verify_pnp between overlapping rendered views (per pair), and recall and
  refusals on a small set of views of a test world and of another world.

Prints one line per figure. Nothing here decides a result: timings only.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np


def views_figures(n_db: int = 40, n_queries: int = 20, seed: int = 0) -> dict:
    from bridge.worldgen import firefighter_area
    from groundstation.place.features import Extractor
    from groundstation.place.index import PlaceIndex
    from groundstation.place.verify import verify_keyframes
    from groundstation.place.views import ViewRenderer, camera_pose, keyframe_from_view, pinhole_camera, view_overlap
    from groundstation.place.vocabulary import default_vocabulary
    voc = default_vocabulary()
    cam, ex = pinhole_camera(), Extractor()
    rng = np.random.default_rng(seed)
    view = ViewRenderer(firefighter_area(3))
    db = []
    side = int(math.ceil(math.sqrt(n_db)))
    for n in np.linspace(0, 36, side):
        for e in np.linspace(0, 28, side):
            R, p = camera_pose(n, e, -(view.ground_below(n, e) + 8.0), rng.uniform(0, 2 * math.pi))
            db.append(keyframe_from_view(view, R, p, ex, cam, keyframe_id=len(db), t_ns=len(db) * 10 ** 9))
    t_q = []
    for k in db:
        t0 = time.perf_counter()
        voc.words(k.desc)
        t_q.append(time.perf_counter() - t0)
    idx = PlaceIndex(":memory:", voc)
    idx.add_all(db)
    hit1 = hit5 = ok = 0
    t_v, pos_err = [], []
    for q in range(n_queries):
        n, e = rng.uniform(0, 36), rng.uniform(0, 28)
        R, p = camera_pose(n, e, -(view.ground_below(n, e) + rng.uniform(6, 10)), rng.uniform(0, 2 * math.pi),
                           math.radians(rng.uniform(0, 10)), rng.uniform(0, 2 * math.pi))
        kq = keyframe_from_view(view, R, p, ex, cam, vehicle="mav2", keyframe_id=10_000 + q)
        ranked = [c.image_id - 1 for c in idx.query(voc.bow(kq.desc), 5)]
        ov = np.array([view_overlap(kq, k, cam) for k in db])
        good = ov >= 0.5 * ov.max()                      # the same place: at least half the best overlap
        hit1 += bool(ranked) and bool(good[ranked[0]])
        hit5 += bool(good[ranked].any()) if ranked else False
        for r in ranked[:3]:
            t0 = time.perf_counter()
            v = verify_keyframes(kq, db[r], cam)
            t_v.append(time.perf_counter() - t0)
            if v.accepted:
                ok += 1
                pos_err.append(np.linalg.norm(np.linalg.inv(v.T_cam_world)[:3, 3] - p))
                break
    other = ViewRenderer(firefighter_area(7))
    refused = tried = 0
    for q in range(n_queries):
        n, e = rng.uniform(0, 36), rng.uniform(0, 28)
        R, p = camera_pose(n, e, -(other.ground_below(n, e) + rng.uniform(6, 10)), rng.uniform(0, 2 * math.pi))
        kq = keyframe_from_view(other, R, p, ex, cam, vehicle="mav9", keyframe_id=20_000 + q)
        for c in idx.query(voc.bow(kq.desc), 5):
            tried += 1
            refused += not verify_keyframes(kq, db[c.image_id - 1], cam).accepted
    return dict(features=float(np.mean([len(k.desc) for k in db])), quantise_ms=float(np.median(t_q)) * 1e3,
                recall1=hit1 / n_queries, recall5=hit5 / n_queries, verified=ok / n_queries,
                pos_err_cm_max=100 * float(max(pos_err, default=float("nan"))), verify_ms=float(np.median(t_v)) * 1e3,
                other_world_refused=f"{refused}/{tried}")


def main(argv: list[str] | None = None) -> int:
    from groundstation.place.index import bench
    ap = argparse.ArgumentParser(prog="python -m groundstation.place.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", default="1000,10000", help="database sizes")
    ap.add_argument("--no-views", action="store_true", help="skip the rendered views (index timings only)")
    a = ap.parse_args(argv)
    for n in (int(x) for x in a.images.split(",")):
        r = bench(n)
        print(f"index {r['images']} images ({r['words_per_image']:.0f} words each, {r['postings']} postings): "
              f"add {r['add_ms']:.2f} ms/image, query median {r['query_ms_median']:.2f} ms, "
              f"p95 {r['query_ms_p95']:.2f} ms; in SQL {r['query_sql_ms']:.0f} ms")
    if not a.no_views:
        v = views_figures()
        print(f"views (world 3, {v['features']:.0f} features each): quantise {v['quantise_ms']:.2f} ms/image; "
              f"recall@1 {v['recall1']:.2f}, @5 {v['recall5']:.2f} (a view with at least half the best overlap); verified in the top 3 "
              f"{v['verified']:.2f}, position error max {v['pos_err_cm_max']:.1f} cm; verify_pnp {v['verify_ms']:.1f} ms/pair; "
              f"another world (7): {v['other_world_refused']} candidates refused")
    return 0


if __name__ == "__main__":
    sys.exit(main())
