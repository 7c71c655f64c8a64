"""Speed of the report's ranking and paper-ordering tables: each model's bootstrap computed once
and shared by its comparisons, against every comparison bootstrapped on its own, same run.

    .venv/bin/python bench/report.py --workdir bench-accuracy-work [--repeat 2]

Reads the work directory's test evaluations as the report stage does (``posepipe.stages.report``),
for each convention, and builds the ranking (``posepipe.report.tables.ranking``) and the paper's
orderings (``paper_claims``) twice: ``shared`` as the report does, and ``per comparison`` with
fresh models whose bootstrap is dropped before each use, so that every standard error and paired
difference is bootstrapped again. Checks that both give the same rows, and prints seconds of
each and their ratio (wall-clock on a shared machine: only the ratio within one run means
something). Results: bench/results/report/.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import record

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

from posepipe.report import tables
from posepipe.report.document import ranked_model


class Unshared(tables.RankedModel):
    """A RankedModel that bootstraps its errors again at every use."""

    def bootstrap(self):
        self._bootstrap = None
        return super().bootstrap()


def models(workdir: Path, convention: str) -> list[tables.RankedModel]:
    out = []
    for folder in sorted((workdir / "evaluations").iterdir()):
        if (folder / "test" / "metrics.json").is_file():
            ranked = ranked_model(tables.load_evaluation(folder / "test"), convention)
            if ranked is not None:
                out.append(ranked)
    return out


def tables_of(ranked: list[tables.RankedModel]):
    return tables.ranking(ranked), tables.paper_claims(ranked)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", type=Path, default=Path("bench-accuracy-work"))
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    for convention in ("camera", "paper"):
        loaded = models(args.workdir, convention)
        seconds = {"shared": [], "per comparison": []}
        for _ in range(args.repeat):  # interleaved
            for name, cls in (("shared", tables.RankedModel), ("per comparison", Unshared)):
                ranked = [cls(**{f.name: getattr(m, f.name) for f in dataclasses.fields(m) if f.init}) for m in loaded]
                tic = time.perf_counter()
                result = tables_of(ranked)
                seconds[name].append(time.perf_counter() - tic)
                if name == "shared":
                    expected = result
                elif result != expected:
                    raise SystemExit(f"{convention}: the shared bootstrap changed the tables")
        best = {name: min(s) for name, s in seconds.items()}
        print(f"{convention}: {len(loaded)} models, {len(expected[0])} ranking rows, {len(expected[1])} orderings; "
              f"shared {best['shared']:.1f} s, per comparison {best['per comparison']:.1f} s: "
              f"{best['per comparison'] / best['shared']:.1f}x (same rows)")
    return 0


if __name__ == "__main__":
    sys.exit(record.run("report", main))
