import subprocess
import sys


def test_import_is_light():
    code = "import sys, tz3d; print(any(m in sys.modules for m in ('gmsh', 'pyvista', 'matplotlib')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
