"""Build this package with colcon into an ament prefix (``install/``).

``make setup`` calls it so that the executables exist where ``ros2 run`` and
the orchestrator look for them: ``<prefix>/lib/carry_follower/<exe>``.  The
build is a ``--symlink-install``: edits to the sources take effect without
rebuilding.  Tests call :func:`colcon_build` to build into a temporary
workspace.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

SOURCE = Path(__file__).resolve().parents[2]


def colcon_build(install_base: Path, build_base: Path, symlink: bool = True,
                 source: Path = SOURCE, log_base: Path | None = None,
                 timeout: float = 600.0) -> subprocess.CompletedProcess:
    colcon = shutil.which("colcon", path=str(Path(sys.executable).parent)) \
        or shutil.which("colcon")
    if colcon is None:
        raise RuntimeError("colcon not found: install requirements-dev.txt")
    cmd = [colcon]
    if log_base is not None:
        cmd += ["--log-base", str(log_base)]
    cmd += ["build", "--paths", str(source), "--build-base", str(build_base),
            "--install-base", str(install_base), "--event-handlers",
            "console_direct-"]
    if symlink:
        cmd.append("--symlink-install")
    env = dict(os.environ)
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return subprocess.run(cmd, cwd=str(source), env=env, capture_output=True,
                          text=True, timeout=timeout)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--install-base", default="install")
    ap.add_argument("--build-base", default="build")
    ap.add_argument("--log-base", default="log")
    args = ap.parse_args(argv)
    res = colcon_build(Path(args.install_base).resolve(),
                       Path(args.build_base).resolve(),
                       log_base=Path(args.log_base).resolve())
    if res.returncode != 0:
        sys.stderr.write(res.stdout + res.stderr)
        print("colcon build failed", file=sys.stderr)
        return res.returncode
    print(f"built carry_follower into {Path(args.install_base).resolve()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
