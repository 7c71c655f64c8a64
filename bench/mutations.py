"""Scripted mutations of the training half (and of the cache's promises): does the suite notice?

Each mutation replaces one exact snippet of a product file (the snippet must occur exactly
once) in a throwaway copy of the package (``posepipe`` = pipeline/posepipe/ + stages/ + manifests/),
then runs the tests named for it against that copy (``PYTHONPATH`` first, so the copy shadows
the editable install; the script checks that it does). A mutant is *killed* when the tests
fail, *survived* when they pass.

    .venv/bin/python bench/mutations.py              # every mutation
    .venv/bin/python bench/mutations.py -k label     # the ones whose name contains "label"

Prints one line per mutant and ``killed K / N``; ``--json FILE`` writes the results.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import record

ROOT = Path(__file__).resolve().parents[1]
DATA, LOSSES, PREDICT, LOOP = ("pipeline/posepipe/training/data.py", "pipeline/posepipe/models/losses.py",
                               "pipeline/posepipe/training/predict.py", "pipeline/posepipe/training/loop.py")
# the one loader (datasets + train)
SAMPLER, H5SETS = "pipeline/posepipe/datasets/sampler.py", "pipeline/posepipe/datasets/h5sets.py"
# the test most likely to fail first (pytest -x stops there)
BATCH_TESTS = ["tests/training/test_data.py::test_each_sample_reaches_the_loss_with_its_own_dictionary_rows",
               "tests/training/test_data.py::test_each_batch_holds_r_rendered_and_r_real_per_category",
               "tests/training/test_data.py::test_an_epoch_draws_every_real_sample_once"]
# the batch tests run preloaded (data.preload = auto); a mutant of the streamed path only is seen as a
# preloaded / streamed difference
STREAM_TESTS = BATCH_TESTS + ["tests/stages/test_train.py::test_preloaded_and_streamed_batches_train_the_same_model"]
ONE_LOADER_TESTS = ["tests/training/test_data.py::test_train_stage_batches_are_the_public_samplers_items"]
LOSS_TESTS = ["tests/models/test_losses_worked.py", "tests/models/test_losses.py"]
PREDICT_TESTS = ["tests/training/test_predict.py", "tests/models/test_losses_worked.py", "tests/models/test_losses.py"]
HEADS = "pipeline/posepipe/models/heads.py"
EPOCH_TESTS = ["tests/training/test_data.py::test_each_epoch_draws_other_batches_reproducibly"]
UNLABELLED_TESTS = ["tests/training/test_data.py::test_rows_the_dictionary_leaves_unlabelled_never_reach_a_batch"]
CACHE, DEMO = "pipeline/posepipe/core/cache.py", "pipeline/posepipe/cli/demo.py"
CAD = "pipeline/posepipe/synth/procedural_cad.py"
SYMMETRY_TESTS = ["tests/synth/test_procedural_cad.py"]
TABLES = "pipeline/posepipe/core/tables.py"
REPORT_CELL_TESTS = ["tests/report/test_tables.py::test_category_table_cells_written_by_hand"]
DIGEST_TESTS = ["tests/core/test_cache.py"]
DEMO_TESTS = ["tests/cli/test_demo.py"]
BN_MERGE_TESTS = ["tests/cli/test_train_distributed.py::test_two_processes_merge_batchnorm_statistics_as_promised"]

# name, file, old snippet, new snippet, tests
MUTATIONS = [
    # ---- dataset -> sampler -> batch -> targets (the mutations first)
    ("batch: one source, category 0", SAMPLER, "for row in streams[(c, s)][step * n:(step + 1) * n]]",
     "for row in streams[(categories[0], data.sources[0])][step * n:(step + 1) * n]]", BATCH_TESTS),
    ("hard labels shifted one bin", H5SETS, "self.labels[index] = labels", "self.labels[index] = (labels + 1) % self.k",
     BATCH_TESTS),
    ("soft labels reversed (streamed)", H5SETS, '["soft_labels"][self._soft_row[row]],',
     '["soft_labels"][self._soft_row[row]][::-1],', STREAM_TESTS),
    ("soft labels reversed (preloaded)", H5SETS, "out[mask] = table[self._soft_row[rows[mask]]]",
     "out[mask] = table[self._soft_row[rows[mask]]][:, ::-1]", BATCH_TESTS),
    ("other category's key poses (loop)", LOOP, "self.centers[category] if self.centers.shape[1]",
     "self.centers[(category + 1) % self.centers.shape[0]] if self.centers.shape[1]", BATCH_TESTS),
    ("other category's key poses (loaded)", DATA, "Dictionary(np.stack(centers),",
     "Dictionary(np.roll(np.stack(centers), 1, axis=0),", BATCH_TESTS),
    ("r per source also for one source", SAMPLER, "return r if len(sources) == 2 else 2 * r", "return r", BATCH_TESTS),
    ("2 r per source for both", SAMPLER, "return r if len(sources) == 2 else 2 * r", "return 2 * r", BATCH_TESTS),
    ("soft label of another row", H5SETS, "self._soft_row[index] = np.arange(len(index))",
     "self._soft_row[index] = np.arange(len(index))[::-1]", BATCH_TESTS),
    ("category of each sample = 0 (streamed)", H5SETS, '"category": np.int64(self.categories[row]),',
     '"category": np.int64(0),', STREAM_TESTS),
    ("category of each sample = 0 (preloaded)", DATA, "category.append(d.categories[used])",
     "category.append(0 * d.categories[used])", BATCH_TESTS),
    ("target of the next row", H5SETS, 'note=" (the target of this representation and convention)")',
     'note=" (the target of this representation and convention)")[(np.arange(n) + 1) % n]', BATCH_TESTS),
    ("image of the next row (streamed)", H5SETS, 'return self._file()["images"][row]',
     'return self._file()["images"][(row + 1) % len(self._file()["images"])]', STREAM_TESTS),
    ("image of the next row (preloaded)", H5SETS, "out[at] = resize_images(chunk, size)",
     "out[at] = resize_images(np.roll(chunk, 1, axis=0), size)", BATCH_TESTS),
    ("pools: half of each category", SAMPLER, "pools[(ci, source)] = pool",
     "pools[(ci, source)] = pool[: max(1, len(pool) // 2)]", BATCH_TESTS),
    ("camera target for paper runs", H5SETS, "return base + convention_suffix(convention)", "return base",
     ["tests/stages/test_train.py::test_missing_target_column_names_the_file"]),
    ("same batches every epoch", SAMPLER, "(seed, trial, epoch, c, s)", "(seed, trial, c, s)",
     EPOCH_TESTS + ONE_LOADER_TESTS),
    ("unlabelled rows kept", H5SETS, "keep &= self.dictionary.labels >= 0", "keep &= True", UNLABELLED_TESTS),
    ("unlabelled rows given label 0", H5SETS, "self.labels = np.full(rows, -1, dtype=np.int64)",
     "self.labels = np.full(rows, 0, dtype=np.int64)", UNLABELLED_TESTS),
    ("train batches not the sampler's (seed + 1)", LOOP,
     "self.setup.per_category, self.steps, self.seeds.seed,",
     "self.setup.per_category, self.steps, self.seeds.seed + 1,", ONE_LOADER_TESTS),
    # ---- losses
    ("re: mean instead of sum", LOSSES, "return ((target - pose) ** 2).sum(-1)",
     "return ((target - pose) ** 2).mean(-1)", LOSS_TESTS),
    ("rg: squared geodesic", LOSSES, "return geodesic(repr, target, pose)",
     "return geodesic(repr, target, pose) ** 2", LOSS_TESTS),
    ("ms: residual of the argmax bin", LOSSES, "z_true = _pick(centers, label)\n        return alpha",
     "z_true = _pick(centers, logits.argmax(-1))\n        return alpha", LOSS_TESTS),
    ("ms: alpha on ce", LOSSES, "(((target - z_true) - _pick(delta, label)) ** 2).sum(-1) + ce",
     "(((target - z_true) - _pick(delta, label)) ** 2).sum(-1) + alpha * ce", LOSS_TESTS),
    ("mg: true bin instead of argmax", LOSSES,
     "best = logits.argmax(-1)\n        geodesic_term = geodesic(", "best = label\n        geodesic_term = geodesic(",
     LOSS_TESTS),
    ("mg: no quaternion normalisation", LOSSES, "s = s / geo.safe_norm(s).clamp(min=1e-12)[..., None]", "s = s",
     LOSS_TESTS),
    ("mr: left composition", LOSSES,
     "predicted = to_rotmat(repr, _pick(centers, best)) @ geo.rotvec_to_rotmat(_pick(delta, best))",
     "predicted = geo.rotvec_to_rotmat(_pick(delta, best)) @ to_rotmat(repr, _pick(centers, best))", LOSS_TESTS),
    ("mle: no transpose", LOSSES, "to_rotmat(repr, z_true).transpose(-1, -2)", "to_rotmat(repr, z_true)",
     LOSS_TESTS),
    ("mp: mean instead of softmax weights", LOSSES, "geodesic_term = (p * per_bin).sum(-1)",
     "geodesic_term = per_bin.mean(-1)", LOSS_TESTS),
    ("mx: ce instead of KL", LOSSES, "classification_term = _kl(soft_label, logits) if kind.uses_soft_labels else ce",
     "classification_term = ce", LOSS_TESTS),
    ("KL reversed", LOSSES, "return F.kl_div(F.log_softmax(logits, -1), soft, reduction=\"none\").sum(-1)",
     "return (F.softmax(logits, -1) * (F.log_softmax(logits, -1) - torch.log(soft.clamp(min=1e-12)))).sum(-1)",
     LOSS_TESTS),
    ("alpha dropped", LOSSES, "return alpha * geodesic_term + classification_term",
     "return geodesic_term + classification_term", LOSS_TESTS),
    ("per-bin Delta: always bin 0", LOSSES, "return per_bin.gather(1, index[:, None, None]",
     "return per_bin.gather(1, 0 * index[:, None, None]", LOSS_TESTS),
    # ---- prediction rule
    ("predict: argmin bin", LOSSES, "best = logits.argmax(-1)\n    z = _pick(centers, best)",
     "best = logits.argmin(-1)\n    z = _pick(centers, best)", PREDICT_TESTS),
    ("predict: Delta ignored", LOSSES, "return to_rotmat(repr, compose(repr, z, dy))", "return to_rotmat(repr, z)",
     PREDICT_TESTS),
    ("predict: mr left composition", LOSSES, "return to_rotmat(repr, z) @ geo.rotvec_to_rotmat(dy)",
     "return geo.rotvec_to_rotmat(dy) @ to_rotmat(repr, z)", PREDICT_TESTS),
    ("predictor: category 0's key poses", PREDICT, "centers = self.network.centers[cat] if self.k else None",
     "centers = self.network.centers[cat * 0] if self.k else None", PREDICT_TESTS),
    ("predictor: logits as probabilities", PREDICT, 'torch.softmax(outputs64["logits"], -1).cpu().numpy()',
     'outputs64["logits"].cpu().numpy()', PREDICT_TESTS),
    ("predictor: convention ignored", PREDICT, "result = rotations_in_both(rotation, predictor.convention)",
     'result = rotations_in_both(rotation, "camera")', ["tests/stages/test_evaluate.py"]),
    ("predict: regression pose negated", LOSSES, 'return to_rotmat(repr, outputs["pose"])',
     'return to_rotmat(repr, -outputs["pose"])', PREDICT_TESTS),
    ("predict: Delta of bin 0", LOSSES, 'dy = _pick(_delta_per_bin(outputs["delta"], logits.shape[-1]), best)',
     'dy = _pick(_delta_per_bin(outputs["delta"], logits.shape[-1]), 0 * best)', PREDICT_TESTS),
    ("predictor: rows of a chunk reversed", PREDICT, "rotations[start:start + len(chunk)] = r.cpu().numpy()",
     "rotations[start:start + len(chunk)] = r.cpu().numpy()[::-1]", PREDICT_TESTS),
    ("predictor: rotation transposed", PREDICT, "result = rotations_in_both(rotation, predictor.convention)",
     "result = rotations_in_both(rotation.transpose(0, 2, 1), predictor.convention)",
     ["tests/stages/test_evaluate.py"]),
    # ---- BatchNorm statistics (per-category heads; merged across torch.distributed ranks)
    ("grouped BatchNorm: biased running variance", HEADS, "unbiased = var * count / (count - 1).clamp(min=1)",
     "unbiased = var", ["tests/models/test_heads.py"]),
    ("grouped BatchNorm: momentum 0.9", HEADS,
     "def __init__(self, groups: int, features: int, eps: float = 1e-5, momentum: float = 0.1)",
     "def __init__(self, groups: int, features: int, eps: float = 1e-5, momentum: float = 0.9)",
     ["tests/models/test_heads.py"]),
    ("ranks: backbone statistics not averaged", LOOP, "        dist.all_reduce(buf)\n        buf.div_(info.world)",
     "        pass", BN_MERGE_TESTS),
    ("ranks: head statistics summed, not the owner's", LOOP, "merged = buf * own", "merged = buf.clone()",
     BN_MERGE_TESTS),
    # ---- the cache's promises (README): the size-and-mtime shortcut; a second demo does nothing
    ("digest cache: no shortcut", CACHE, "if entry and entry[0] == st.st_size and entry[1] == st.st_mtime_ns:",
     "if False:", DIGEST_TESTS),
    ("digest cache: mtime ignored", CACHE, "entry[1] == st.st_mtime_ns:", "True:", DIGEST_TESTS),
    ("digest cache: size ignored", CACHE, "entry and entry[0] == st.st_size and", "entry and", DIGEST_TESTS),
    ("demo: every step forced", DEMO, "results = run_chain(steps, workdir, force=force,",
     "results = run_chain(steps, workdir, force=True,", DEMO_TESTS),
    # ---- procedural CAD models: mirror-symmetric about x = 0 (docs/synth.md)
    ("procedural CAD: shifted in x", CAD, "shift[0] = 0.0  # already symmetric in x", "shift[0] = 1e-3",
     SYMMETRY_TESTS),
    ("procedural CAD: one face left out", CAD, "f = np.concatenate(self.faces)\n",
     "f = np.concatenate(self.faces)[1:]\n", SYMMETRY_TESTS),
    # ---- report cells (mean ± std with the stated digits)
    ("report: std with the mean's digits + 1", TABLES, 'text += f"{separator}{stat[\'std\']:.{digits}f}"',
     'text += f"{separator}{stat[\'std\']:.{digits + 1}f}"', REPORT_CELL_TESTS),
    ("report: a std of 0 left out", TABLES, 'if stat.get("std") is not None:', 'if stat.get("std"):',
     REPORT_CELL_TESTS),
]


def package_copy(where: Path) -> Path:
    pkg = where / "posepipe"
    shutil.copytree(ROOT / "pipeline" / "posepipe", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "stages", pkg / "stages", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "manifests", pkg / "manifests")
    return pkg


def product_path(pkg: Path, rel: str) -> Path:
    return pkg / Path(rel).relative_to("pipeline/posepipe")


def run_mutant(name, rel, old, new, tests, timeout) -> dict:
    with tempfile.TemporaryDirectory(prefix="posepipe-mutant-") as tmp:
        pkg = package_copy(Path(tmp))
        path = product_path(pkg, rel)
        text = path.read_text()
        if text.count(old) != 1:
            return {"name": name, "file": rel, "result": "stale", "detail": f"snippet found {text.count(old)} times"}
        path.write_text(text.replace(old, new))
        env = {**os.environ, "PYTHONPATH": tmp + os.pathsep + os.environ.get("PYTHONPATH", ""),
               "PYTHONDONTWRITEBYTECODE": "1"}
        check = subprocess.run([sys.executable, "-c", "import posepipe; print(posepipe.__file__)"], env=env,
                               capture_output=True, text=True, cwd=ROOT)
        if not check.stdout.strip().startswith(tmp):
            raise SystemExit(f"the copy does not shadow the installed package: {check.stdout} {check.stderr}")
        try:
            done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests],
                                  env=env, capture_output=True, text=True, cwd=ROOT, timeout=timeout)
            failed = done.returncode != 0
            tail = [l for l in done.stdout.splitlines() if l.startswith("FAILED") or "passed" in l or "failed" in l]
            detail = tail[0] if tail else done.stdout[-200:]
        except subprocess.TimeoutExpired:
            failed, detail = True, "timeout"
    return {"name": name, "file": rel, "result": "killed" if failed else "survived", "detail": detail}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-k", default="", help="only mutations whose name contains this")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--timeout", type=float, default=600)
    args = parser.parse_args(argv)
    results = []
    # fast (loss, prediction) mutants first
    for name, rel, old, new, tests in sorted(MUTATIONS, key=lambda m: m[4] in (BATCH_TESTS, STREAM_TESTS)):
        if args.k and args.k not in name:
            continue
        result = run_mutant(name, rel, old, new, tests, args.timeout)
        results.append(result)
        print(f"{result['result']:8s} {name:42s} {rel}: {result['detail']}", flush=True)
    killed = sum(r["result"] == "killed" for r in results)
    print(f"killed {killed} / {len(results)}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(record.run("mutations", main))
