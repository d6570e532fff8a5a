"""The import graph of the whole project has no cycle, function-local imports included, and
the check finds one when a module imports back up (see docs/architecture.md)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "calibration", "firmware_sim", "groundstation")

# Run in a fresh interpreter on the tree given as argv[1]: grimp reads every import statement
# of every module (inside functions and ``if TYPE_CHECKING`` blocks too) and the cycles are the
# strongly connected components of the module graph with more than one module.
_CYCLES = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import grimp

graph = grimp.build_graph(*sys.argv[2:], cache_dir=None)
index, low, stack, on, comps, n = {}, {}, [], set(), [], [0]

def visit(v):
    work = [(v, iter(sorted(graph.find_modules_directly_imported_by(v))))]
    index[v] = low[v] = n[0]; n[0] += 1; stack.append(v); on.add(v)
    while work:
        node, it = work[-1]
        for w in it:
            if w not in index:
                index[w] = low[w] = n[0]; n[0] += 1; stack.append(w); on.add(w)
                work.append((w, iter(sorted(graph.find_modules_directly_imported_by(w)))))
                break
            if w in on:
                low[node] = min(low[node], index[w])
        else:
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    w = stack.pop(); on.discard(w); comp.append(w)
                    if w == node:
                        break
                if len(comp) > 1:
                    comps.append(sorted(comp))

for m in sorted(graph.modules):
    if m not in index:
        visit(m)
print(json.dumps(comps))
"""


def import_cycles(tree: Path) -> list[list[str]]:
    """The import cycles among the project's modules in ``tree`` (each a sorted list)."""
    proc = subprocess.run([sys.executable, "-c", _CYCLES, str(tree), *PACKAGES],
                          capture_output=True, text=True, timeout=300, cwd=tree)
    assert proc.returncode == 0, proc.stderr
    cycles: list[list[str]] = json.loads(proc.stdout)
    return cycles


def test_no_import_cycle_between_any_two_modules() -> None:
    assert import_cycles(ROOT) == []


def test_a_function_local_import_back_up_is_a_cycle(tmp_path: Path) -> None:
    tree = tmp_path / "tree"
    tree.mkdir()
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tree / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    # the controller imports geometry; geometry importing the controller inside a function
    # is the kind of cycle that function-local imports used to hide
    geometry = tree / "groundstation" / "geometry.py"
    geometry.write_text(geometry.read_text() + "\n\ndef _late() -> None:\n"
                        "    from groundstation.control import controller  # noqa\n")
    cycles = import_cycles(tree)
    assert ["groundstation.control.controller", "groundstation.geometry"] in cycles
