"""Both notebooks run top to bottom (nbclient, the current interpreter's kernel).

Each notebook runs in a child process: the kernel client's event loop and sockets
then never leak into the test session (they surfaced later as unraisable warnings).
"""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).parents[1] / "notebooks"
RUNNER = textwrap.dedent("""
    import sys, nbformat
    from nbclient import NotebookClient
    nb = nbformat.read(sys.argv[1], as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": sys.argv[2]}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    print("cells", len(nb.cells), "errors", len(errors))
    sys.exit(1 if errors else 0)
""")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["quickstart.ipynb", "paper_case.ipynb"])
def test_notebook_runs(name, tmp_path):
    res = subprocess.run(
        [sys.executable, "-c", RUNNER, str(NOTEBOOKS / name), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "errors 0" in res.stdout
