"""The documents point at what exists: every repository path in README.md and docs/*.md names a file
or folder of the checkout, every link to a document reaches it (and its heading), the README stays
a front door (at most 10 KB), and no document speaks of one machine's temporary paths or of
sessions. The same path check runs on the docstrings and comments of the code."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
TOP = {p.name for p in ROOT.iterdir() if not p.name.startswith(".git")}
# a path ending so is a repository file wherever it sits (".csv" and ".json" are also work-directory
# files, so they count only under a repository folder)
SOURCE_SUFFIXES = (".py", ".md", ".toml", ".sh", ".cfg")
# paths relative to a work directory or a dataset root, not to the checkout
NOT_REPOSITORY = ("data/", "runs/", "evaluations/", "report/", "previews/", "figures/", "posepipe-work/",
                  "bench-accuracy-work/", "syn_images_cropped_bkg_overlaid/", "Annotations/", "Images/", "CAD/",
                  "PASCAL/", "Image_sets/", "meshes/", "trial-", "../shared/", "$", "~", "/")
PLACEHOLDER = re.compile(r"[<>{}*\[\]]|\.\.\.|DIR|FILE|ROOT|HEAD|NAME")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
INLINE = re.compile(r"`([^`\n]+)`")
LINK = re.compile(r"\]\(([^)\s]+)\)")


def prose(text: str) -> str:
    """The text without its fenced code blocks (commands there name machines' paths freely)."""
    return FENCE.sub("", text)


def repository_paths(text: str) -> list[str]:
    """The words of backticked spans that name a path of the checkout: a word with a slash whose
    first part is a top-level entry of the repository (or the package folder ``posepipe/``, which is
    not one), or that ends like a source file."""
    found = []
    for span in INLINE.findall(text):
        for word in span.split():
            word = word.split("::")[0].strip(",;:()'\"")
            if "/" not in word or PLACEHOLDER.search(word) or word.startswith(NOT_REPOSITORY) or "://" in word:
                continue
            first = word.split("/")[0]
            if first in TOP or first == "posepipe" or word.endswith(SOURCE_SUFFIXES):
                found.append(word)
    return found


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    return {slug(m.group(1)) for m in re.finditer(r"^#{1,6} (.+)$", prose(path.read_text()), re.M)}


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_repository_path_in_a_document_exists(doc):
    missing = [p for p in repository_paths(prose(doc.read_text())) if not (ROOT / p).exists()]
    assert not missing, f"{doc.name} names paths that do not exist: {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_link_of_a_document_reaches_a_file_and_its_heading(doc):
    broken = []
    for target in LINK.findall(prose(doc.read_text())):
        if re.match(r"[a-z]+://|mailto:", target):
            continue
        file, _, anchor = target.partition("#")
        path = (doc.parent / file).resolve() if file else doc
        if not path.exists():
            broken.append(target)
        elif anchor and path.suffix == ".md" and anchor not in anchors(path):
            broken.append(target)
    assert not broken, f"{doc.name} links to what does not exist: {broken}"


def test_the_readme_is_a_front_door_of_at_most_10_kb():
    assert (ROOT / "README.md").stat().st_size <= 10 * 1024


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_no_document_speaks_of_sessions_temporary_paths_or_issue_numbers(doc):
    text = doc.read_text()
    for pattern in (r"\bsessions?\b", r"/tmp\b", r"\bissue #?\d+", r"(?<![\w/(])#\d+\b"):
        hits = re.findall(rf".{{0,30}}{pattern}.{{0,30}}", text, re.I)
        assert not hits, f"{doc.name}: {hits}"


def test_every_document_is_reached_from_the_readme_or_another_document():
    linked = set()
    for doc in DOCS:
        for target in LINK.findall(prose(doc.read_text())):
            path = (doc.parent / target.partition("#")[0]).resolve()
            if path != doc.resolve():
                linked.add(path)
    unreached = [p.name for p in DOCS[1:] if p.resolve() not in linked]
    assert not unreached, f"no document links to {unreached}"


def _code_paths(folders: list[str]) -> list[str]:
    bad = []
    for folder in folders:
        for source in sorted((ROOT / folder).rglob("*.py")):
            for number, line in enumerate(source.read_text().splitlines(), 1):
                if "`" in line:
                    bad += [f"{source.relative_to(ROOT)}:{number}: {p}" for p in repository_paths(line)
                            if not (ROOT / p).exists()]
    return bad


def test_the_bench_scripts_name_paths_that_exist():
    assert not _code_paths(["bench"])


def test_the_package_docstrings_name_paths_that_exist():
    assert not _code_paths(["pipeline", "stages"])


def test_the_path_finder_sees_repository_paths_and_leaves_the_rest():
    text = ("`pipeline/posepipe/names.py`, `posepipe/data/x.json`, `training/loop.py`, "
            "`bench/jitter.py --objects 24`, `tests/test_x.py::test_y`, `runs/<run>/`, `report/index.html`, "
            "`data/pascal3d`, `../shared/paper/README.md`, `manifests/models/<MODEL>.toml`, `posepipe.datasets`, "
            "`/data/PASCAL3D+_release1.1`")
    assert repository_paths(text) == ["pipeline/posepipe/names.py", "posepipe/data/x.json", "training/loop.py",
                                      "bench/jitter.py", "tests/test_x.py"]
    assert slug("2026-12-15: bf16 for `small_flat`") == "2026-12-15-bf16-for-small_flat"
    assert slug("Kill -9 at a random point") == "kill--9-at-a-random-point"
    assert slug("Scaling out on dask.distributed") == "scaling-out-on-daskdistributed"
