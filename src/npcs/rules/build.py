"""Building the compiled rules: the sources' hash, the extension, an in-place rebuild.

The extension ``npcs.rules._rules`` is compiled from ``_rules.pyx`` and the ``.pxi`` files it
includes. The build writes the SHA-256 of every one of those sources (and of this file, which
holds the compiler flags) into the module (``SOURCE_HASH``) and beside it (``_rules.hash``), so
that ``npcs.rules`` can tell, before importing it, whether the module was built from the
sources present: a changed rule is never run stale.

This file is read by ``setup.py`` by path (it needs only the standard library, and Cython and
numpy when it builds), and runs as ``python -m npcs.rules.build`` to rebuild in place.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
MODULE = "npcs.rules._rules"
HASH_FILE = "_rules.hash"
HASH_PXI = "_hash.pxi"
COMPILE_ARGS = ["-O2", "-ffp-contract=off", "-fno-fast-math"]
"""No fused multiply-adds nor fast math: the rules' arithmetic is IEEE, operation by operation,
so every engine and every machine computes the same bits."""


def sources(root: Path = HERE) -> list[Path]:
    """The files the extension is compiled from, in a fixed order."""
    files = sorted(p for p in root.iterdir() if p.suffix in (".pyx", ".pxi", ".pxd") and p.name != HASH_PXI)
    return [*files, root / "build.py"]


def source_hash(root: Path = HERE) -> str:
    h = hashlib.sha256()
    for p in sources(root):
        h.update(p.name.encode())
        h.update(b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def write_hash(root: Path = HERE) -> str:
    """Write ``_hash.pxi`` (compiled into the module) for the sources as they are now."""
    digest = source_hash(root)
    (root / HASH_PXI).write_text(f'SOURCE_HASH = "{digest}"\n', encoding="ascii")
    return digest


def extensions(root: Path = HERE, *, annotate: bool = False) -> list[object]:
    """The extension list for setuptools (cythonized)."""
    import numpy
    from Cython.Build import cythonize
    from setuptools import Extension

    write_hash(root)
    rel = os.path.relpath(root / "_rules.pyx")
    ext = Extension(
        MODULE,
        [rel],
        include_dirs=[numpy.get_include()],
        extra_compile_args=COMPILE_ARGS,
        define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")],
    )
    return list(
        cythonize(
            [ext],
            compiler_directives={"language_level": 3},
            annotate=annotate,
            quiet=True,
        )
    )


def mark_built(root: Path = HERE, digest: str | None = None) -> None:
    """Record next to the module which sources it was built from."""
    (root / HASH_FILE).write_text((digest or source_hash(root)) + "\n", encoding="ascii")


def build_inplace(root: Path = HERE) -> None:
    """Compile the extension into ``root`` (the package directory of an editable install).

    The module is built in a scratch directory and moved into place with one rename: a process
    that has the old module loaded (a sweep's worker) keeps its copy, never a half-written file.
    Concurrent rebuilds take turns on a lock file; the second finds the work done.
    """
    import fcntl
    import glob
    import tempfile

    from setuptools import setup

    with open(root / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        marker = root / HASH_FILE
        done = marker.read_text(encoding="ascii").strip() if marker.is_file() else None
        if done == source_hash(root) and glob.glob(str(root / "_rules*.so")):
            return
        digest = write_hash(root)
        package_dir = root.parent.parent  # .../src
        cwd = os.getcwd()
        with tempfile.TemporaryDirectory(prefix="npcs-rules-") as scratch:
            try:
                os.chdir(package_dir)
                setup(
                    name="npcs-rules",
                    ext_modules=extensions(root),
                    script_args=[
                        "build_ext",
                        "-q",
                        "--build-lib",
                        scratch,
                        "--build-temp",
                        os.path.join(scratch, "t"),
                    ],
                    package_dir={"": "."},
                )
            finally:
                os.chdir(cwd)
            built = glob.glob(os.path.join(scratch, "npcs", "rules", "_rules*.so"))
            if len(built) != 1:
                raise RuntimeError(f"the build left {len(built)} modules, expected one")
            target = root / os.path.basename(built[0])
            tmp = root / f".{target.name}.{os.getpid()}.tmp"
            import shutil

            shutil.copy2(built[0], tmp)
            os.replace(tmp, target)
        mark_built(root, digest)


def rebuild_in_subprocess(root: Path = HERE) -> None:
    """Run :func:`build_inplace` in a fresh interpreter; raise RuntimeError with the
    compiler's last line when it fails."""
    import subprocess  # here, not at the top: every import of npcs.rules reads this file

    # run this file by its path: importing the npcs package would load the stale module
    proc = subprocess.run(
        [sys.executable, str(root / "build.py")], cwd=str(root), capture_output=True, text=True
    )
    if proc.returncode != 0:
        lines = [x for x in (proc.stderr or proc.stdout).splitlines() if x.strip()]
        raise RuntimeError(lines[-1] if lines else f"exit status {proc.returncode}")


if __name__ == "__main__":  # pragma: no cover - a developer's command
    build_inplace()
    print(f"built {MODULE} from {source_hash()[:12]}")
