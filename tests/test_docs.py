"""The documentation a user reads holds in a clone: every relative link and every repository
path that README.md, CHANGELOG.md, docs/ and the package's own notes (crrl_mj/**/*.md) cite
exists, every cited test exists, every documented ``python -m`` module and train / eval option
exists, no page points at a machine's own folders, and the text speaks of the product, not of
who made it when."""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).parents[1]
# Copies of evaluation run folders: their reports link plots that the repository does not keep,
# and mkdocs.yml leaves them out of the site for that reason.
RAW_RESULTS = ROOT / "docs" / "results" / "paper" / "evaluation"
PAGES = sorted([ROOT / "README.md", ROOT / "CHANGELOG.md"] + list((ROOT / "crrl_mj").rglob("*.md"))
               + [p for p in (ROOT / "docs").rglob("*.md") if RAW_RESULTS not in p.parents])
# Every text file the docs ship (results' logs, configs and summaries too), for the checks of
# machine paths and of work-period prose.
TEXT = sorted(set(PAGES) | {p for p in (ROOT / "docs").rglob("*")
                            if p.suffix in {".md", ".txt", ".json", ".yaml"} and p.is_file()})
# Issue numbers belong in CHANGELOG.md (and the git log) only.
NOT_CHANGELOG = [p for p in PAGES if p.name != "CHANGELOG.md"]

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
REPO_PATH = re.compile(r"(?<![\w./-])((?:crrl_mj|docs|tests|benchmarks|\.ci)/[\w./*-]*[\w*])(::[\w:]+)?")
TOP_FILES = re.compile(r"`((?:README|CHANGELOG)\.md|constraints\.txt|pyproject\.toml|mkdocs\.yml|LICENSE)`")
PEOPLE = re.compile(r"\b(sessions?|coordinators?|engineers?)\b", re.IGNORECASE)
ISSUE = re.compile(r"\bissues? \d+", re.IGNORECASE)
MACHINE = re.compile(r"(/work/|\.\./shared|/home/|/root/|/tmp/)")


def _name(page: Path) -> str:
    return str(page.relative_to(ROOT))


def _strip_code_blocks(text: str) -> str:
    return re.sub(r"```.*?```", "", text, flags=re.DOTALL)


@pytest.mark.parametrize("page", PAGES, ids=_name)
def test_relative_links_resolve(page: Path) -> None:
    missing = []
    for target in LINK.findall(_strip_code_blocks(page.read_text())):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue  # a URL or an anchor on the same page
        path = unquote(target.split("#", 1)[0])
        if not (page.parent / path).exists():
            missing.append(target)
    assert not missing, f"{_name(page)} links to files a clone does not have: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=_name)
def test_cited_repository_paths_exist(page: Path) -> None:
    text = page.read_text()
    missing = []
    for path, test in REPO_PATH.findall(text):
        path = path.rstrip(".")
        if any(c in path for c in "<>{}") or re.fullmatch(r"crrl_mj/\w+-v\d+", path):
            continue  # a placeholder or a Gymnasium id, not a file
        found = list(ROOT.glob(path)) if "*" in path else [ROOT / path] if (ROOT / path).exists() else []
        if not found:
            missing.append(path)
        elif test:
            names = [n for n in test.split("::") if n]
            source = found[0].read_text()
            missing += [f"{path}::{n}" for n in names
                        if not re.search(rf"^\s*(?:def|class) {re.escape(n)}\b", source, re.MULTILINE)]
    missing += [f for f in TOP_FILES.findall(text) if not (ROOT / f).exists()]
    assert not missing, f"{_name(page)} cites paths a clone does not have: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=_name)
def test_tests_cited_after_their_file_exist(page: Path) -> None:
    """A line may cite more tests of the file named before it as `::test_name`."""
    missing = []
    for line in page.read_text().splitlines():
        current = None
        for token in re.findall(r"`([^`]+)`", line):
            file = re.match(r"(tests/[\w/]+\.py)", token)
            if file:
                current = ROOT / file.group(1)
            elif token.startswith("::") and current is not None and current.exists():
                name = token[2:].split("::")[0]
                if not re.search(rf"^\s*(?:def|class) {re.escape(name)}\b", current.read_text(), re.MULTILINE):
                    missing.append(f"{current.relative_to(ROOT)}::{name}")
    assert not missing, f"{_name(page)} cites tests that do not exist: {missing}"


def test_docs_pages_cited_by_the_code_exist() -> None:
    """Docstrings, help texts and comments that send the reader to a page name one that exists."""
    missing = set()
    for folder in ("crrl_mj", "benchmarks", "tests"):
        for source in (ROOT / folder).rglob("*.py"):
            for path in re.findall(r"(?<![\w./-])(docs/[\w./-]+\.(?:md|png))", source.read_text()):
                if not (ROOT / path).exists():
                    missing.add(f"{source.relative_to(ROOT)}: {path}")
    assert not missing, sorted(missing)


@pytest.mark.parametrize("page", TEXT, ids=_name)
def test_no_machine_paths(page: Path) -> None:
    hits = sorted(set(MACHINE.findall(page.read_text())))
    assert not hits, f"{_name(page)} cites a machine's own folders: {hits}"


@pytest.mark.parametrize("page", TEXT, ids=_name)
def test_text_speaks_of_the_product(page: Path) -> None:
    hits = [line.strip()[:100] for line in page.read_text().splitlines() if PEOPLE.search(line)]
    assert not hits, f"{_name(page)} speaks of who made it when (history goes to git log): {hits}"


@pytest.mark.parametrize("page", NOT_CHANGELOG, ids=_name)
def test_issue_numbers_only_in_the_changelog(page: Path) -> None:
    hits = [line.strip()[:100] for line in page.read_text().splitlines() if ISSUE.search(line)]
    assert not hits, f"{_name(page)} names issues (they belong in CHANGELOG.md): {hits}"


def test_readme_is_a_short_guide_with_the_two_quick_start_commands() -> None:
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 400
    quick = text.split("## Quick start", 1)[1].split("```bash\n", 1)[1].split("```", 1)[0]
    assert quick == ('pip install -e . -c constraints.txt && python -m crrl_mj.train task=tjunction\n'
                     'pip install -e ".[test]" -c constraints.txt && python -m pytest -q\n')
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'pip install -e ".[test]" -c constraints.txt && python -m pytest -q' in ci


def test_every_page_is_in_the_site_navigation() -> None:
    nav = (ROOT / "mkdocs.yml").read_text()
    pages = [p.relative_to(ROOT / "docs").as_posix() for p in (ROOT / "docs").glob("*.md")]
    pages += [p.relative_to(ROOT / "docs").as_posix() for p in (ROOT / "docs" / "api").glob("*.md")]
    assert [p for p in pages if f": {p}" not in nav] == []


COMMAND = re.compile(r"python -m (crrl_mj(?:\.\w+)*)(?!\.<)((?:[ \t]+(?:\\\n[ \t]*)?[^\s`|]+)*)")


def _commands(module: str) -> list[str]:
    """The option words of every documented ``python -m <module>`` command."""
    found = []
    for page in PAGES:
        for name, args in COMMAND.findall(page.read_text()):
            if name == module:
                found.append(args)
    return found


def test_documented_modules_run_as_commands() -> None:
    missing = set()
    for page in PAGES:
        for name, _ in COMMAND.findall(page.read_text()):
            spec = importlib.util.find_spec(name)
            if spec is None or (spec.submodule_search_locations is not None
                                and importlib.util.find_spec(f"{name}.__main__") is None):
                missing.add(f"{_name(page)}: python -m {name}")
    assert not missing, sorted(missing)


@pytest.mark.parametrize(("module", "config"), [("crrl_mj.train", "crrl_mj.train.config:TrainConfig"),
                                                ("crrl_mj.eval", "crrl_mj.eval.config:EvalConfig")])
def test_documented_options_exist(module: str, config: str) -> None:
    """Every ``key=`` a documented train or eval command passes is an option of its schema."""
    mod, cls = config.split(":")
    fields = {f.name for f in dataclasses.fields(getattr(importlib.import_module(mod), cls))}
    known = fields | {"task", "preset", "grid"}
    unknown = set()
    for args in _commands(module):
        for key in re.findall(r"(?:^|\s)'?([a-z_]+)=", args):
            if key not in known:
                unknown.add(key)
    assert _commands(module) and not unknown, sorted(unknown)
