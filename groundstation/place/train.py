"""Train the place-recognition vocabulary on rendered views of other worlds than the one flown.

    python -m groundstation.place.train --out groundstation/place/orb_k10_l5.npz

renders, for each world seed (default 1001..1024, never a test seed 1..10), views at random
positions over the 42 m x 32 m firefighter area with the real renderer and sensor model
(bridge.camera: cam0 of the FireFly, exposure and noise), 3-15 m above the highest ground
within 2 m below the camera, at a random heading and tilted up to 15 deg from nadir; extracts
the keyframe features of each (groundstation.place.features) and trains the vocabulary tree
(groundstation.place.vocabulary) on them. Everything is seeded: the same command gives the same
tree and weights (the same digest, 87ac37824ffb37af for the shipped file; only the timings in
train_info differ). The shipped vocabulary came from the default command (its train_info holds
the figures: images, descriptors, seconds).

Time: 600 views, 923,282 descriptors, 96,969 words; rendering and extraction 122 s and the
tree 10 s on this 2-core machine lightly shared; 422 s and 43 s in a rerun while four jobs
shared it (the same digest). The renders are what the time goes to.

A stage in hloc's manner: `CONF` is the default configuration, `main(conf, output_path)` runs it.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from common.errors import SflyError
from groundstation.place.features import Extractor, FeatureConfig
from groundstation.place.views import ViewRenderer, random_poses
from groundstation.place.vocabulary import DEFAULT_FILE, Vocabulary, VocabularyError

log = logging.getLogger(__name__)

TEST_SEEDS = range(1, 11)          # worlds the tests and benchmarks fly: never trained on


@dataclass(frozen=True)
class TrainConfig:
    seeds: tuple[int, ...] = tuple(range(1001, 1025))
    views_per_seed: int = 25
    k: int = 10
    depth: int = 5
    seed: int = 0                          # the Generator of poses, noise and k-means++
    max_iter: int = 10
    alt_m: tuple[float, float] = (3.0, 15.0)
    tilt_deg: float = 15.0
    features: FeatureConfig = field(default_factory=FeatureConfig)


CONF = TrainConfig()


def training_descriptors(conf: TrainConfig) -> Iterator[np.ndarray]:
    """The descriptors of every training view, world by world."""
    from bridge.worldgen import firefighter_area
    bad = sorted(set(conf.seeds) & set(TEST_SEEDS))
    if bad:
        raise VocabularyError(f"world seeds {bad} are test seeds ({TEST_SEEDS.start}..{TEST_SEEDS.stop - 1}); "
                              "the vocabulary is trained on other worlds")
    rng = np.random.default_rng(conf.seed)
    extract = Extractor(conf.features)
    for s in conf.seeds:
        view = ViewRenderer(firefighter_area(int(s)), noise_seed=int(rng.integers(1 << 31)))
        for R, p in random_poses(view, conf.views_per_seed, rng, conf.alt_m, conf.tilt_deg):
            _, desc = extract(view.render(R, p))
            yield desc
        log.info("train: world %d rendered", s)


def main(conf: TrainConfig = CONF, output_path: Path | str | None = DEFAULT_FILE) -> Vocabulary:
    t0 = time.perf_counter()
    descs = list(training_descriptors(conf))
    t1 = time.perf_counter()
    cfg = asdict(conf)
    info = dict(worlds=f"firefighter_area seeds {min(conf.seeds)}..{max(conf.seeds)}" if conf.seeds else "",
                config=cfg, render_extract_s=round(t1 - t0, 1))
    voc = Vocabulary.train(descs, k=conf.k, depth=conf.depth, seed=conf.seed, max_iter=conf.max_iter, info=info)
    voc.train_info["train_s"] = round(time.perf_counter() - t1, 1)
    if output_path is not None:
        voc.save(output_path)
    return voc


def _seeds(text: str) -> tuple[int, ...]:
    if "-" in text:
        a, b = text.split("-", 1)
        return tuple(range(int(a), int(b) + 1))
    return tuple(int(x) for x in text.split(","))


def cli(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m groundstation.place.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_FILE, help="vocabulary file to write (.npz)")
    ap.add_argument("--seeds", type=_seeds, default=CONF.seeds, help="world seeds, e.g. 1001-1024 or 1001,1005")
    ap.add_argument("--views", type=int, default=CONF.views_per_seed, help="views per world")
    ap.add_argument("--k", type=int, default=CONF.k, help="branching factor")
    ap.add_argument("--depth", type=int, default=CONF.depth, help="levels")
    ap.add_argument("--seed", type=int, default=CONF.seed, help="the training Generator's seed")
    a = ap.parse_args(argv)
    conf = replace(CONF, seeds=a.seeds, views_per_seed=a.views, k=a.k, depth=a.depth, seed=a.seed)
    try:
        voc = main(conf, a.out)
    except SflyError as exc:
        print(f"train: {exc}", file=sys.stderr)
        return 1
    i = voc.train_info
    print(f"{a.out}: {voc.n_words} words (k={voc.k}, depth={voc.depth}) from {i['images']} views, "
          f"{i['descriptors']} descriptors of {i['worlds']}; render+extract {i['render_extract_s']} s, "
          f"training {i['train_s']} s; digest {voc.digest}")
    return 0


if __name__ == "__main__":
    sys.exit(cli())
