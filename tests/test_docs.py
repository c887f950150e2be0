"""The documentation the code cites exists: every "docs/architecture.md, section X" names a heading."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CITATION = re.compile(r"docs/architecture\.md,\s+section\s+([^\n]*)")


def _headings() -> set[str]:
    text = (ROOT / "docs" / "architecture.md").read_text()
    return {m.group(1).strip() for m in re.finditer(r"^#{2,4}\s+(.+)$", text, flags=re.M)}


def test_every_architecture_citation_names_a_section():
    headings = _headings()
    cited: dict[str, list[str]] = {}
    for folder in ("lio", "network", "filter", "tools", "tests"):
        for f in (ROOT / folder).rglob("*.py"):
            if f.name == "test_docs.py":
                continue
            for m in CITATION.finditer(f.read_text()):
                cited.setdefault(m.group(1), []).append(str(f.relative_to(ROOT)))
    assert cited, "no citation found: the pattern is wrong"
    # a citation is followed by other text on its line: it must start with a heading and end there
    missing = {
        s: files for s, files in cited.items() if not any(re.match(re.escape(h) + r"(?![\w-])", s) for h in headings)
    }
    assert not missing, f"sections cited but not in docs/architecture.md: {missing}"


def test_no_citation_of_documents_outside_the_repository():
    bad = []
    for folder in ("lio", "network", "filter", "tools"):
        for f in (ROOT / folder).rglob("*.py"):
            if re.search(r"DESIGN(\.md)? section|shared/reference", f.read_text()):
                bad.append(str(f.relative_to(ROOT)))
    assert not bad, bad


def test_readme_python_example_runs(tmp_path, capsys):
    """The README's Python API example, on a simulated walk in place of the PyShoe trial it names."""
    from lio.data.simulator import simulate_dataset

    block = re.search(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    assert block, "the README has no Python example"
    seq_file = sorted(simulate_dataset(tmp_path / "sim", n_sequences=3, duration_s=15.0, seed=2).glob("*.h5"))[0]
    code, n = re.subn(r'read_sequence\("[^"]+"\)', f"read_sequence({str(seq_file)!r})", block.group(1))
    assert n == 1
    exec(compile(code, "README.md", "exec"), {})
    printed = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in printed[:3]] == ["network", "ekf", "smoother"]
    assert float(printed[-1]) > 0  # the EKF's ATE in metres
