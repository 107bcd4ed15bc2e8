"""A virtual environment outside the source tree for testing an installed wheel.

It must import the dependencies (numpy, scipy, ...) the running interpreter has, but none of its fusionkit:
CI installs the checkout editable into the system python, and scikit-build-core's editable install puts an
import hook on sys.meta_path from a .pth file, which shadows any wheel installed later, even in a venv that
sees the system site-packages. So the venv sees the parent's site-packages through a folder of links that
leaves out every fusionkit distribution and every .pth file.
"""

from __future__ import annotations

import site
import subprocess
import venv
from pathlib import Path


def _parent_site_dirs() -> list[Path]:
    dirs = [*site.getsitepackages(), site.getusersitepackages()]
    return [Path(d) for d in dict.fromkeys(dirs) if Path(d).is_dir()]


def _leave_out(name: str) -> bool:
    lowered = name.lower()
    return "fusionkit" in lowered or lowered.endswith(".pth") or lowered == "__pycache__"


def fresh_venv(path: Path) -> Path:
    """Create the venv at ``path`` and return its python."""
    venv.create(path, with_pip=False, symlinks=True)
    python = path / "bin" / "python"
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    deps = path / "borrowed"
    deps.mkdir()
    for site_dir in _parent_site_dirs():
        for entry in site_dir.iterdir():
            link = deps / entry.name
            if not _leave_out(entry.name) and not link.exists():  # the first site dir wins, as on sys.path
                link.symlink_to(entry)
    # a path listed in a .pth is added to sys.path; the .pth files inside it are not run
    Path(purelib, "borrowed.pth").write_text(f"{deps}\n")
    return python
