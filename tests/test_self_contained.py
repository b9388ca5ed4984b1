"""The repository stands on its own: no tracked file sends the reader to a file outside it.

A clone has no specification file or shared folder next to it, so citations go to the thesis
(by section and equation) or to the project's own docs (docs/protocol.md for the rig protocol,
docs/plants.md and docs/control.md for the departures from the printed thesis), and every
relative link in README.md and docs/*.md resolves to a file of the repository.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Built from pieces so that this file does not match its own patterns.
FORBIDDEN = [
    ("the external specification file", re.compile(re.escape("SPEC" + ".md"))),
    ("a citation of the external specification", re.compile(r"\bSPEC" + r"(\s+section|\s+\d+\b|:)")),
    ("a path into the shared folder", re.compile(re.escape("shared" + "/"))),
    ("an absolute path of the build machine", re.compile(re.escape("/" + "work/"))),
    ("the external protocol file", re.compile(re.escape("rig-protocol" + "-v1"), re.IGNORECASE)),
]

_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_FENCE = re.compile(r"^\s*(```|~~~)")


def _tracked_files() -> list[Path]:
    git = shutil.which("git")
    if git is None:
        pytest.skip("git is not installed")
    r = subprocess.run([git, "ls-files", "-z"], check=False, cwd=ROOT, capture_output=True)
    if r.returncode != 0:
        pytest.skip("not a git checkout")
    names = [n for n in r.stdout.decode("utf-8", "replace").split("\0") if n]
    return [ROOT / n for n in names]


def _text(path: Path) -> str | None:
    try:
        data = path.read_bytes()
    except OSError:  # listed but deleted in the work tree
        return None
    if b"\0" in data[:8192]:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _docs() -> list[Path]:
    return [p for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))] if p.is_file()]


def test_no_file_points_outside_the_repository():
    files = set(_tracked_files()) | set(_docs())
    problems = []
    for path in sorted(files):
        text = _text(path)
        if text is None:
            continue
        for lineno, line in enumerate(text.splitlines(), 1):
            for what, pattern in FORBIDDEN:
                if pattern.search(line):
                    problems.append(f"{path.relative_to(ROOT)}:{lineno}: {what}: {line.strip()[:100]}")
    assert not problems, "files that send the reader outside the repository:\n" + "\n".join(problems)


def test_the_word_shared_alone_is_allowed():
    # ordinary English ("the shared parser", "a shared 2-core machine") is not a path
    line = "the shared parser runs on a shared 2-core machine"
    assert not any(p.search(line) for _, p in FORBIDDEN)


def _links(text: str) -> list[tuple[int, str]]:
    out = []
    in_fence = False
    for lineno, line in enumerate(text.splitlines(), 1):
        if _FENCE.match(line):
            in_fence = not in_fence
            continue
        if in_fence:
            continue
        line = re.sub(r"`[^`]*`", "", line)  # inline code is not a link
        out.extend((lineno, m.group(1)) for m in _LINK.finditer(line))
    return out


def test_relative_markdown_links_resolve():
    _tracked_files()  # skip outside a checkout, like the test above
    problems = []
    checked = 0
    for doc in _docs():
        for lineno, target in _links(doc.read_text(encoding="utf-8")):
            if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("#"):
                continue  # http:, https:, mailto:, or an anchor in the same page
            path = target.split("#", 1)[0].split("?", 1)[0]
            checked += 1
            if path.startswith("/") or not (doc.parent / path).exists():
                problems.append(f"{doc.relative_to(ROOT)}:{lineno}: {target}")
    assert checked > 0
    assert not problems, "links to files that do not exist:\n" + "\n".join(problems)


def test_protocol_doc_is_linked_from_readme_and_rig_doc():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    rig = (ROOT / "docs" / "rig.md").read_text(encoding="utf-8")
    assert any(t == "docs/protocol.md" for _, t in _links(readme))
    assert any(t.split("#")[0] == "protocol.md" for _, t in _links(rig))
