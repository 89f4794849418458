"""The documentation holds: README.md, CHANGELOG.md and docs/*.md.

- every relative link and image resolves, and every ``#anchor`` names a heading of its page
  (GitHub's anchor slugs);
- every ``z3d ...`` command line in a shell code block names a command of the app, and each
  ``--option`` it uses is one that command's ``--help`` lists (resolved in-process);
- ``docs/cli.md`` is what ``python3 -m z3d.cli.docgen`` prints;
- the pages name no machine's absolute paths and no working periods ("session 3").

The test reads the tree as it is: a page another branch adds counts once it is merged.
"""

from __future__ import annotations

import re
import unicodedata
from functools import cache
from pathlib import Path

import pytest

from z3d.cli import docgen

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", ROOT / "CHANGELOG.md", *(ROOT / "docs").glob("*.md")])
SHELL_BLOCKS = {"", "bash", "sh", "shell", "console"}
README_MAX_LINES = 250

_FENCE = re.compile(r"^\s*(```+|~~~+)\s*([\w+-]*)")
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HTML_SRC = re.compile(r"<(?:img|a)\b[^>]*?\b(?:src|href)=\"([^\"]+)\"", re.IGNORECASE)
_INLINE_CODE = re.compile(r"(`+).+?\1")


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def _split_blocks(path: Path) -> tuple[list[tuple[int, str]], list[tuple[int, str, list[str]]]]:
    """``(prose lines, code blocks)``: prose as ``(line number, text)``, blocks as ``(line, info, lines)``."""
    prose: list[tuple[int, str]] = []
    blocks: list[tuple[int, str, list[str]]] = []
    fence: str | None = None
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        match = _FENCE.match(line)
        if fence is None and match:
            fence = match.group(1)
            blocks.append((number, match.group(2).lower(), []))
        elif fence is not None and line.strip().startswith(fence) and not line.strip()[len(fence) :].strip():
            fence = None
        elif fence is not None:
            blocks[-1][2].append(line)
        else:
            prose.append((number, line))
    return prose, blocks


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text only
    text = text.replace("`", "").replace("*", "").lower()
    kept = [
        ch
        for ch in text
        if ch in " -" or unicodedata.category(ch)[0] in "LMN" or unicodedata.category(ch) == "Pc"
    ]
    return "".join(kept).replace(" ", "-")


@cache
def anchors(path: Path) -> frozenset[str]:
    """Every anchor of a page, duplicates numbered as GitHub does (``x``, ``x-1``, ...)."""
    prose, _ = _split_blocks(path)
    seen: dict[str, int] = {}
    found = set()
    for _, line in prose:
        match = re.match(r"^(#{1,6})\s+(.*?)\s*#*\s*$", line)
        if not match:
            continue
        slug = github_slug(match.group(2))
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        found.add(slug if count == 0 else f"{slug}-{count}")
    found.update(re.findall(r"<a\s+(?:name|id)=\"([^\"]+)\"", path.read_text(encoding="utf-8")))
    return frozenset(found)


def _links(path: Path) -> list[tuple[int, str]]:
    prose, _ = _split_blocks(path)
    links = []
    for number, line in prose:
        line = _INLINE_CODE.sub("", line)
        links += [(number, target) for target in _LINK.findall(line) + _HTML_SRC.findall(line)]
    return links


def _command_lines(path: Path) -> list[tuple[int, str]]:
    """``z3d ...`` lines of the shell code blocks, continuations joined, comments dropped."""
    _, blocks = _split_blocks(path)
    found = []
    for start, info, lines in blocks:
        if info not in SHELL_BLOCKS:
            continue
        joined: list[tuple[int, str]] = []
        pending = ""
        for offset, line in enumerate(lines, start=start + 1):
            pending += line.rstrip()
            if pending.endswith("\\"):
                pending = pending[:-1] + " "
                continue
            joined.append((offset, pending))
            pending = ""
        for number, line in joined:
            for part in re.split(r"\s(?:&&|\|\||;|\|)\s|;\s*(?:do|then)?\s", line):
                part = part.strip().removeprefix("$ ").strip()
                if part == "z3d" or part.startswith("z3d "):
                    found.append((number, part))
    return found


def _all(collect) -> list[tuple[str, int, str]]:
    return [(_rel(page), number, item) for page in PAGES if page.is_file() for number, item in collect(page)]


def test_pages_exist():
    assert (ROOT / "README.md").is_file() and (ROOT / "docs").is_dir()
    assert len(PAGES) > 3


@pytest.mark.parametrize(
    ("heading", "slug"),
    [
        ("Status", "status"),
        ("Other backbones: WorldMirror and VGGT-Ω", "other-backbones-worldmirror-and-vggt-ω"),
        ("The diffusion core (`z3d.diffusion`)", "the-diffusion-core-z3ddiffusion"),
        (
            "Baselines: Depth Diffusion and LVSM + 3DFM (`z3d.baselines`)",
            "baselines-depth-diffusion-and-lvsm--3dfm-z3dbaselines",
        ),
        ("Scale handling (DECISIONS §5)", "scale-handling-decisions-5"),
        ("`z3d train backbone-export`", "z3d-train-backbone-export"),
        (
            "The evaluation runner: `z3d eval`, the paper's tables",
            "the-evaluation-runner-z3d-eval-the-papers-tables",
        ),
        ("snake_case stays", "snake_case-stays"),
    ],
)
def test_github_slug(heading, slug):
    assert github_slug(heading) == slug


def test_links_and_images_resolve():
    broken = []
    for page in PAGES:
        if not page.is_file():
            continue
        for number, target in _links(page):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
                continue
            path_part, _, anchor = target.partition("#")
            resolved = (page.parent / path_part).resolve() if path_part else page
            where = f"{_rel(page)}:{number}: {target}"
            if not resolved.exists():
                broken.append(f"{where}: no such file")
            elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
                broken.append(f"{where}: no heading with anchor #{anchor} in {resolved.name}")
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_images_are_embedded_from_the_repository():
    """Every embedded image is a file of the repository (not a URL that may go away)."""
    images = []
    for page in PAGES:
        if page.is_file():
            prose, _ = _split_blocks(page)
            images += [(page, n, t) for n, line in prose for t in re.findall(r"!\[[^\]]*\]\(([^)\s]+)", line)]
    assert images, "no images found: the README shows the demo's figure"
    missing = [f"{_rel(p)}:{n}: {t}" for p, n, t in images if not (p.parent / t).is_file()]
    assert not missing, "missing images:\n" + "\n".join(missing)


def test_command_lines_parse():
    lines = _all(_command_lines)
    assert len(lines) > 20
    problems = []
    for page, number, line in lines:
        try:
            resolved = docgen.resolve(line)
        except ValueError as error:
            problems.append(f"{page}:{number}: {error}")
            continue
        if resolved.unknown:
            name = " ".join(("z3d", *resolved.words))
            problems.append(f"{page}:{number}: `{name}` has no option {', '.join(resolved.unknown)}: {line}")
    assert not problems, "command lines that do not match the CLI:\n" + "\n".join(problems)


def test_the_command_checker_catches_drift():
    assert docgen.resolve("z3d predict --images a.png --out x").unknown == ()
    assert docgen.resolve("z3d predict --images a.png --no-such-flag").unknown == ("--no-such-flag",)
    assert docgen.resolve("z3d eval report runs/a [--group low]").words == ("eval", "report")
    with pytest.raises(ValueError, match="no command"):
        docgen.resolve("z3d no-such-command --out x")
    with pytest.raises(ValueError, match="no command"):
        docgen.resolve("z3d train no-such-model --out x")


def test_cli_reference_is_current():
    current = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    assert current == docgen.render(), "docs/cli.md is stale: run `python3 -m z3d.cli.docgen > docs/cli.md`"


def test_every_command_has_a_section_and_an_example():
    text = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    for words, command, _ in docgen.iter_commands():
        assert f"`z3d {' '.join(words)}`" in text
        if not hasattr(command, "list_commands"):
            assert docgen._example(words, command).startswith("z3d " + " ".join(words))


_MACHINE_PATH = re.compile(r"(?<![\w.])/(?:work|root|home|Users)/")
_WORKING_PERIOD = re.compile(
    r"\bsessions?[ -]*\d+|\b(?:this|that|previous|next|last)\s+session\b", re.IGNORECASE
)


def _text_files() -> list[Path]:
    files = [*PAGES, *(ROOT / "benchmarks").glob("*.py"), *(ROOT / "docs").glob("*.sh")]
    files += [p for p in (ROOT / "scripts").rglob("*") if p.is_file()] if (ROOT / "scripts").is_dir() else []
    return [p for p in files if p.is_file()]


def test_no_machine_paths():
    found = [
        f"{_rel(p)}:{n}: {line.strip()}"
        for p in _text_files()
        for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), start=1)
        if _MACHINE_PATH.search(line)
    ]
    assert not found, "absolute machine paths (name data and runs relative to the repository):\n" + "\n".join(
        found
    )


def test_history_is_named_by_what_changed():
    found = [
        f"{_rel(p)}:{n}: {line.strip()}"
        for p in PAGES
        if p.is_file()
        for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), start=1)
        if _WORKING_PERIOD.search(line)
    ]
    assert not found, "history named by working periods (name the version or date instead):\n" + "\n".join(
        found
    )


def test_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= README_MAX_LINES
    for command in (
        'python3 -m pip install torch==2.13.0 && python3 -m pip install -e ".[train,viz,viewer,test,data]"',
        "z3d demo",
        "python3 -m pytest -q",
    ):
        assert command in text, command
    assert "docs/images/demo_qualitative_2to4.png" in text


def test_source_files_name_existing_pages():
    """Docstrings and comments that send the reader to ``docs/<page>.md`` name a page that exists."""
    pattern = re.compile(r"\bdocs/([\w-]+\.(?:md|sh))\b")
    files = [*(ROOT / "src" / "z3d").rglob("*.py"), *(ROOT / "benchmarks").glob("*.py")]
    missing = [
        f"{_rel(p)}:{n}: docs/{page}"
        for p in files
        for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), start=1)
        for page in pattern.findall(line)
        if not (ROOT / "docs" / page).is_file()
    ]
    assert not missing, "references to pages that do not exist:\n" + "\n".join(missing)
