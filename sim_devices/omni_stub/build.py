"""Compile the libHD double (``libhd_stub.c``) into a shared library.

The Omni driver loads the result exactly as it loads the vendor's ``libHD.so``
(``ctypes.CDLL(library_path)``), so tests and anyone running the daemon against
the double use the driver's real code path::

    python -m hapbridge.sim_devices.omni_stub.build out/stub
    hapbridge run --config site.toml   # with library_path = "out/stub/libhd_stub.so"
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from hapbridge.errors import DeviceNotFoundError

HERE = Path(__file__).resolve().parent
SOURCES = (HERE / "libhd_stub.c", HERE / "libhd_stub.h")
LIBRARY_NAME = "libhd_stub.so"
CFLAGS = ("-O2", "-std=gnu11", "-fPIC", "-shared", "-Wall", "-Wextra", "-fvisibility=hidden")
LIBS = ("-lpthread", "-lm")


def build(out_dir: str | os.PathLike, *, force: bool = False) -> Path:
    """Compile the stub into ``out_dir/libhd_stub.so`` unless it is up to date.

    Parameters
    ----------
    out_dir : path
        Folder for the library (created if missing).
    force : bool
        Compile even when the library is newer than the sources.

    Returns
    -------
    Path
        The shared library.

    Raises
    ------
    DeviceNotFoundError
        When no C compiler is found.
    RuntimeError
        When the compiler fails (its output is in the message).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lib = out / LIBRARY_NAME
    newest = max(p.stat().st_mtime for p in SOURCES)
    if not force and lib.exists() and lib.stat().st_mtime >= newest:
        return lib
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if not cc:
        raise DeviceNotFoundError("no C compiler (gcc or cc) found to build the libHD stub")
    # Compile to a temporary name and rename: parallel test workers may build
    # at the same time, and a reader must never load a half-written library.
    fd, tmp = tempfile.mkstemp(prefix=".libhd_stub.", suffix=".so", dir=out)
    os.close(fd)
    cmd = [cc, *CFLAGS, "-o", tmp, str(SOURCES[0]), *LIBS]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        os.unlink(tmp)
        raise RuntimeError(f"building the libHD stub failed ({' '.join(cmd)}):\n{proc.stderr}")
    os.replace(tmp, lib)
    return lib


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else Path("out/omni_stub")
    print(build(out, force="--force" in args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
