"""Where the shipped parameter files are (one helper for the demos and the precompile step)."""
from __future__ import annotations

import importlib.util
from pathlib import Path


def shipped_config(pkg: str, name: str) -> Path:
    """The shipped parameter file: installed share/ dir, else the package's source tree."""
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    try:
        f = Path(get_package_share_directory(pkg)) / "config" / name
        if f.is_file():
            return f
    except PackageNotFoundError:
        pass
    spec = importlib.util.find_spec(pkg)
    src = Path(spec.origin).resolve().parents[1] if spec and spec.origin else Path(".")
    return src / "config" / name
