"""The quickstart notebook runs top to bottom on CPU with the tiny preset (as CI executes it).

Code cells are executed in order in one fresh interpreter; IPython line magics (the ``%pip``
install, skipped anyway when the package is importable) become no-ops; IPython's ``display``
prints a text form outside a notebook.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "quickstart.ipynb"

RUNNER = r'''
import json, sys
import matplotlib; matplotlib.use("Agg")
nb = json.load(open(sys.argv[1]))
ns = {"__name__": "__main__"}
for i, cell in enumerate(nb["cells"]):
    if cell["cell_type"] != "code":
        continue
    src = "".join(cell["source"])
    src = "\n".join((l[: len(l) - len(l.lstrip())] + "pass  # " + l.lstrip()) if l.lstrip().startswith(("%", "!")) else l
                     for l in src.splitlines())
    print(f"--- cell {i}", flush=True)
    exec(compile(src, f"cell{i}", "exec"), ns)
print("NOTEBOOK OK", flush=True)
'''


def test_outputs_are_cleared_in_git():
    nb = json.loads(NOTEBOOK.read_text())
    assert all(not c.get("outputs") for c in nb["cells"] if c["cell_type"] == "code")
    assert any("colab-badge" in "".join(c["source"]) for c in nb["cells"])


def test_notebook_runs_top_to_bottom_on_cpu(tmp_path):
    env = dict(os.environ, TRVAE_NOTEBOOK_TINY="1", PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    p = subprocess.run([sys.executable, "-c", RUNNER, str(NOTEBOOK)], cwd=tmp_path, capture_output=True, text=True,
                       timeout=1200, env=env)
    assert p.returncode == 0 and "NOTEBOOK OK" in p.stdout, (p.stdout[-3000:], p.stderr[-3000:])
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    assert (tmp_path / "eval.mp4").stat().st_size > 10_000
    assert (tmp_path / "runs" / "notebook-flock-4a" / "eval.json").is_file()
