"""The manual tells the truth: the tutorial's Python runs as written and prints the numbers its
text shows; every Python block of the how-to guides and the tutorial parses, and every sj.<name>
it uses exists."""

import ast
import os
import re
import types
from pathlib import Path

import sandwich_jax as sj

ROOT = Path(__file__).resolve().parents[1]


def _blocks(page: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "docs" / page).read_text(), flags=re.S)


def _attribute_chains(tree) -> set[tuple[str, ...]]:
    """Every sj.a.b... written in the code, as ("a", "b", ...)."""
    chains = set()
    for node in ast.walk(tree):
        names = []
        while isinstance(node, ast.Attribute):
            names.append(node.attr)
            node = node.value
        if isinstance(node, ast.Name) and node.id == "sj" and names:
            chains.add(tuple(reversed(names)))
    return chains


def test_every_python_block_of_the_tutorial_and_the_how_to_guides_parses_and_names_what_exists():
    for page in ("tutorial.md", "howto.md"):
        blocks = _blocks(page)
        assert blocks, page
        for code in blocks:
            tree = ast.parse(code)
            for chain in _attribute_chains(tree):
                owner = sj
                for i, name in enumerate(chain):
                    if i and not isinstance(owner, (type, types.ModuleType)):
                        break  # a method of a value (report.counts), not a name of the package
                    assert hasattr(owner, name), f"docs/{page} names sj.{'.'.join(chain)}, which does not exist"
                    owner = getattr(owner, name)


def test_the_tutorial_runs_as_written_and_prints_what_it_shows(tmp_path):
    """Steps 1-3 (the Monte Carlo, the layer certificate, the checker) in one namespace, in a
    scratch folder; the numbers in the text are read from the page, not written here."""
    text = (ROOT / "docs" / "tutorial.md").read_text()
    code = "\n".join(b for b in _blocks("tutorial.md"))
    here = os.getcwd()
    os.chdir(tmp_path)
    try:
        ns: dict = {}
        exec(compile(code, "docs/tutorial.md", "exec"), ns)
    finally:
        os.chdir(here)
    counts = ns["report"].counts()
    shown = re.search(r"\{'draws': (\d+), 'reached': (\d+),.*?'violated': (\d+),", text, flags=re.S)
    assert (counts["draws"], counts["reached"], counts["violated"]) == tuple(map(int, shown.groups()))
    widest = re.search(r"the widest draw: (\d+), width/eps ([0-9.]+)", text)
    assert ns["i"] == int(widest[1]) and f"{float(ns['report'].width_ratio[ns['i']]):.3f}" == widest[2]
    cells = re.search(r"\('certified', (\d+)\)", text)
    assert (ns["cert"].status, ns["cert"].cells) == ("certified", int(cells[1]))
    claim = re.search(r"```\n(Proven for every parameter.*?)\n```", text, flags=re.S)[1]
    assert ns["cert"].claim() == " ".join(claim.split())
    kept = re.search(r"'holds: (\d+) kept cells", text)
    assert ns["v"].holds and ns["v"].message.startswith(f"holds: {kept[1]} kept cells")
