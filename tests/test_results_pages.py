"""benchmarks/results/ holds pages (*.md) and the data behind them; both stay readable as a record.

- Every page says where its numbers come from: a line that starts ``Measured at commit X`` (or
  ``Measured at commits X, Y``; in a quote, ``> Measured at ...``), naming the machine after it.
- Every other file (json, png, txt, ...) is named by some page, so nothing is kept that no table
  uses. A page names a file by its path, or by the path of the folder that holds it followed by
  ``/`` (``closed_loop/before/``), either path relative to the page's own folder or to
  benchmarks/results/. Only the holding folder counts, not one further up: naming
  ``closed_loop/`` covers ``closed_loop/cem_corner_actions.json``, not ``closed_loop/before/...``.
"""

import os
import re
from pathlib import Path

import pytest

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
COMMIT_LINE = re.compile(r"^(?:> )?Measured at commits? [0-9a-f]{7,40}\b", re.MULTILINE)


def pages(root: Path = RESULTS) -> dict[Path, str]:
    return {p: p.read_text() for p in sorted(root.rglob("*.md"))}


def data_files(root: Path = RESULTS) -> list[Path]:
    return [p for p in sorted(root.rglob("*")) if p.is_file() and p.suffix != ".md"]


def _names(path: Path, page: Path, root: Path, folder: bool) -> set[str]:
    tail = "/" if folder else ""
    return {path.relative_to(root).as_posix() + tail, Path(os.path.relpath(path, page.parent)).as_posix() + tail}


def _mentions(text: str, name: str) -> bool:
    # a whole path: not the tail of a longer name, nor a folder's prefix of a deeper path
    return re.search(r"(?<![\w.-])" + re.escape(name) + r"(?![\w*-]|\.\w)", text) is not None


def _named(f: Path, page: Path, text: str, root: Path) -> bool:
    names = _names(f, page, root, folder=False)
    if f.parent != root:
        names |= _names(f.parent, page, root, folder=True)
    return any(_mentions(text, n) for n in names)


def unreferenced(root: Path = RESULTS) -> list[str]:
    texts = pages(root)
    return [f.relative_to(root).as_posix() for f in data_files(root)
            if not any(_named(f, p, t, root) for p, t in texts.items())]


def without_commit_line(root: Path = RESULTS) -> list[str]:
    return [p.relative_to(root).as_posix() for p, t in pages(root).items() if not COMMIT_LINE.search(t)]


def test_every_page_names_the_commit_it_was_measured_at():
    bad = without_commit_line()
    assert not bad, "add a 'Measured at commit X on MACHINE' line near the top of:\n" + "\n".join(bad)


def test_every_data_file_is_named_by_a_page():
    bad = unreferenced()
    assert not bad, "name these from the page whose table they back, or delete them:\n" + "\n".join(bad)


@pytest.mark.parametrize("text, referenced", [
    ("Per-trial JSON: `runs/before/`.", True),              # the holding folder
    ("JSON: `runs/before/a.json`.", True),                  # the file itself
    ("(benchmarks/results/runs/before/a.json)", True),
    ("Per-trial JSON is in `runs/`.", False),               # a folder further up
    ("`runs/before_old/`", False),                          # another folder that starts the same
    ("`runs/before/a.json.bak`", False),
    ("`runs/before/a*.json`", False),
])
def test_the_rule_sees_what_it_looks_for(tmp_path, text, referenced):
    (tmp_path / "runs" / "before").mkdir(parents=True)
    (tmp_path / "runs" / "before" / "a.json").write_text("{}")
    (tmp_path / "page.md").write_text("# A page\n\nMeasured at commit 0123abc on a CPU.\n\n" + text + "\n")
    assert unreferenced(tmp_path) == ([] if referenced else ["runs/before/a.json"])
    assert without_commit_line(tmp_path) == []


def test_a_page_from_inside_a_data_folder_names_files_relative_to_itself(tmp_path):
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "a.json").write_text("{}")
    (tmp_path / "runs" / "table.md").write_text("The JSON beside this table: `a.json`.\n")
    assert unreferenced(tmp_path) == []
    assert without_commit_line(tmp_path) == ["runs/table.md"]
