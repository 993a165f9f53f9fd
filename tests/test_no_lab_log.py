"""The documentation and the code speak of the model, not of how the work went.

No file says which working period, ticket or ticket item a thing came from: the
patterns below find those words (case-insensitive) in README.md, MODEL.md,
CHANGELOG.md (its version headings, which carry dates, excepted), docs/, notebooks/,
benchmarks/, experiments/, tests/ and sbhl_jax/, and each test fails listing
file:line for every hit. Words that only look alike are let through: a curve named
"file#0", an item of a list in an error message.
"""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# the words, spelled in two pieces so that this file passes its own check
PERIOD, TICKET = "ses" + "sion", "is" + "sue"

PATTERNS = [
    # a working period, numbered or not ("in <period> 8", "this <period>'s machine")
    re.compile(rf"\b{PERIOD}s?\b", re.I),
    # a ticket by number: "<ticket> 12", "<ticket>s 4 and 5", "<ticket> #12", "#12"
    re.compile(rf"\b{TICKET}s? #?\d+", re.I),
    re.compile(r"(?<![\w&/#])#\d+\b"),
    # an item of a ticket: "item 3a", "(item 6)", "items 3-6"; not an error message's
    # 'item 1' of a list, which a test matches in quotes
    re.compile(r"\bitems? \d+[a-z]?\b(?![\"'])", re.I),
]

SUFFIXES = {".md", ".py", ".ipynb", ".toml", ".yml", ".yaml", ".txt", ".cc", ".h"}
SELF = Path(__file__).resolve()

DOCUMENTATION = ["README.md", "MODEL.md", "CHANGELOG.md", "mkdocs.yml", "docs", "notebooks"]
CODE = ["benchmarks", "experiments", "tests", "sbhl_jax"]


def files(entries):
    for entry in entries:
        path = ROOT / entry
        if path.is_file():
            yield path
        elif path.is_dir():
            for p in sorted(path.rglob("*")):
                if p.is_file() and p.suffix in SUFFIXES and "__pycache__" not in p.parts:
                    yield p


def hits(entries):
    found = []
    for path in files(entries):
        if path.resolve() == SELF:
            continue
        rel = path.relative_to(ROOT).as_posix()
        for n, line in enumerate(
            path.read_text(encoding="utf-8", errors="replace").splitlines(), 1
        ):
            if rel == "CHANGELOG.md" and re.match(r"^## \[[^\]]+\]", line):
                continue  # a version heading and its date
            for pattern in PATTERNS:
                m = pattern.search(line)
                if m:
                    found.append(f"{rel}:{n}: {m.group(0)!r}: {line.strip()[:100]}")
                    break
    return found


@pytest.mark.parametrize("entries", [DOCUMENTATION, CODE], ids=["documentation", "code"])
def test_no_lab_log(entries):
    found = hits(entries)
    assert not found, f"{len(found)} lines speak of the work's history:\n" + "\n".join(found)


def test_the_patterns_find_what_they_should_and_nothing_else():
    should = [
        f"as in {PERIOD} 8",
        f"{PERIOD.title()}s 8-11 timed",
        f"{TICKET} 12's target",
        "see #12",
        "(item 3a)",
        f"{TICKET.title()} #4",
    ]
    should_not = [
        'names == ["two#0"]',
        'match="item 1"',
        f"an {TICKET} with the solver",
        "colour '#'",
        "&#12;",
    ]
    for text in should:
        assert any(p.search(text) for p in PATTERNS), text
    for text in should_not:
        assert not any(p.search(text) for p in PATTERNS), text
