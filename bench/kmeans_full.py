"""Full (Lloyd) K-Means against MiniBatchKMeans for a shared dictionary at the paper's size.

    .venv/bin/python bench/kmeans_full.py                      # 2.4 M axis-angle targets, K = 200
    .venv/bin/python bench/kmeans_full.py --samples 200000     # a quicker look

The released code fits scikit-learn's KMeans on the axis-angle targets of every rendered image
(Render-for-CNN's ~2.4 M); ``posepipe dictionary`` did so only up to ``minibatch_above``
samples (then 50,000) and used MiniBatchKMeans above. This fits both on ``--samples`` synthetic
rendered targets drawn from the synthetic data's per-class pose prior
(``posepipe.synth.scene.sample_pose``, the 12 classes in turn; the ``camera`` convention), with
the dictionary stage's own function (``posepipe.dictionary.kmeans.euclidean_kmeans``: k-means++,
one thread, the seed of a shared dictionary) at ``--n-init`` restarts, and prints the seconds
and the K-Means cost (inertia) of each, and the quantization floor
(median geodesic angle to the nearest key pose) of each dictionary.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import record

from posepipe.dictionary import kmeans as pdict
from posepipe.geometry import so3 as geometry
from posepipe.pascal3d.layout import CLASSES


def rendered_targets(samples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Axis-angle targets (N, 3) and rotations (N, 3, 3) of ``samples`` prior poses."""
    from posepipe.synth.scene import sample_pose

    rng = np.random.default_rng(seed)
    poses = np.array([sample_pose(rng, CLASSES[i % len(CLASSES)]) for i in range(samples)])
    rotations = geometry.viewpoint_to_rotmat(poses[:, 0], poses[:, 1], poses[:, 2], "camera")
    return geometry.rotmat_to_rotvec(rotations), rotations


def fit(points: np.ndarray, k: int, seed: int, n_init: int, minibatch: bool) -> tuple[np.ndarray, float]:
    """The dictionary stage's fit (``euclidean_kmeans``); the centres and the seconds it took."""
    settings = pdict.KMeansSettings(n_init=n_init, minibatch_above=0 if minibatch else len(points) + 1)
    start = time.perf_counter()
    centres = pdict.euclidean_kmeans(points, k, seed, settings)
    return centres, time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=2_400_000)
    parser.add_argument("--k", type=int, default=200)
    parser.add_argument("--n-init", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    targets, rotations = rendered_targets(args.samples, args.seed)
    seed = pdict._sub_seed(args.seed, len(CLASSES))  # a shared dictionary's seed (posepipe.dictionary.fitting)
    print(f"{args.samples} synthetic rendered targets (axis-angle, camera convention), K = {args.k}, "
          f"n_init {args.n_init}, one thread\n")
    print("| method | seconds | K-Means cost (sum of squared distances) | cost / Lloyd's | floor (deg) |")
    print("|---|---:|---:|---:|---:|")
    costs = {}
    for name, minibatch in (("KMeans (Lloyd)", False), ("MiniBatchKMeans (batch 4096)", True)):
        centres, seconds = fit(targets, args.k, seed, args.n_init, minibatch)
        labels = pdict.assign(targets, centres, "axis-angle", "euclidean")
        costs[name] = float(((targets - centres[labels]) ** 2).sum())
        keys = pdict.key_rotations(centres, "axis-angle")
        floor = float(np.median(pdict.quantization_error_deg(rotations, keys, labels)))
        print(f"| {name} | {seconds:.1f} | {costs[name]:.1f} | {costs[name] / costs['KMeans (Lloyd)']:.4f} | "
              f"{floor:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(record.run("kmeans_full", main))
