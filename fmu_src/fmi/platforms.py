"""Binaries of the native FMUs for other platforms, cross-compiled from the FMU's own ``sources/all.c``.

The host build (:func:`fmu_src.fmi.build.compile_binary`, gcc) writes the
``linux64`` binary; :func:`add_binaries` then compiles the unity file
``sources/all.c``, exactly as shipped, with Debian's cross compilers for every
other selected platform and puts each binary into the platform folder of the
FMI version (:func:`binary_folder`).  A platform whose compiler is missing is
skipped with one line naming the Debian package; the FMU is still built for
the others.

Every binary depends on the platform's C runtime and libm only
(:func:`dependencies`, checked after each build): mingw links its libgcc,
libm and C99 printf statically, and the sources call no threads API
(fmu_platform.h times steps with QueryPerformanceCounter on Windows).

Which platforms a build makes is chosen by the caller of the FMU builds
(``build_fmu.py --platforms``) with :func:`targets`; a build outside it (the
tests, library use) makes the host's ``linux64`` binary only.

The pythonfmu FMUs (RollingController.fmu, SnakeMultibodyPlant.fmu) are not
built here: they run in the importer's Python and carry linux64 only.
"""
from __future__ import annotations

import contextlib
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

PLATFORM_HEADER = Path(__file__).resolve().parent / "c" / "fmu_platform.h"
HOST_PLATFORM = "linux64"  # built by native_fmu.compile_binary with the host's gcc

# the same arithmetic on every platform: no fused multiply-add (gcc contracts
# by default where the target has FMA, e.g. every aarch64), as the host build
CROSS_FLAGS = ("-O2", "-ffp-contract=off")


@dataclass(frozen=True)
class Platform:
    arch: str                  # "x86_64", "aarch64"
    system: str                # "linux", "windows", "darwin"
    compiler: str              # the (cross) compiler program
    package: str               # the Debian package that ships it
    suffix: str                # shared library file suffix
    compile_flags: tuple[str, ...]
    link_flags: tuple[str, ...]
    dependency_tool: tuple[str, ...]  # prints the libraries the binary needs
    allowed_dependencies: frozenset[str]


PLATFORMS = {  # keyed by the FMI 2.0 folder name
    "linux64": Platform("x86_64", "linux", "gcc", "gcc", ".so", ("-fPIC", "-fvisibility=hidden"), ("-lm",),
                        ("readelf", "-d"), frozenset({"libc.so.6", "libm.so.6"})),
    "win64": Platform("x86_64", "windows", "x86_64-w64-mingw32-gcc", "mingw-w64", ".dll", (),
                      # libgcc static: no libgcc_s_seh-1.dll next to the FMU
                      ("-static-libgcc", "-lm"), ("x86_64-w64-mingw32-objdump", "-p"),
                      frozenset({"KERNEL32.dll", "msvcrt.dll"})),
    "aarch64-linux": Platform("aarch64", "linux", "aarch64-linux-gnu-gcc", "gcc-aarch64-linux-gnu", ".so",
                              ("-fPIC", "-fvisibility=hidden"), ("-lm",), ("aarch64-linux-gnu-readelf", "-d"),
                              frozenset({"libc.so.6", "libm.so.6"})),
}
# FMI 2.0 names these three; every other platform is its FMI 3.0 tuple (aarch64-linux)
_FMI2_FOLDERS = {("x86_64", "linux"): "linux64", ("x86_64", "windows"): "win64", ("x86_64", "darwin"): "darwin64"}


def binary_folder(arch: str, system: str, fmi_version: int | str = 2) -> str:
    """The folder under ``binaries/`` of an FMU of that FMI version: FMI 3.0
    ``<arch>-<system>`` (x86_64-linux, x86_64-windows, aarch64-linux); FMI 2.0
    linux64 / win64 / darwin64, and the 3.0 tuple where 2.0 names none."""
    if str(fmi_version).startswith("3"):
        return f"{arch}-{system}"
    return _FMI2_FOLDERS.get((arch, system), f"{arch}-{system}")


def platform_named(name: str) -> str:
    """The PLATFORMS key of ``name``, an FMI 2.0 folder or an FMI 3.0 tuple
    (x86_64-windows = win64); ValueError for an unknown one."""
    for key, p in PLATFORMS.items():
        if name in (key, binary_folder(p.arch, p.system, 3)):
            return key
    known = ", ".join(f"{key} ({binary_folder(p.arch, p.system, 3)})" for key, p in PLATFORMS.items())
    raise ValueError(f"unknown platform {name!r}; known: {known}")


def parse_platforms(text: str | None) -> tuple[str, ...]:
    """``"linux64,win64"`` -> the PLATFORMS keys in PLATFORMS order; None: all of them."""
    if text is None:
        return tuple(PLATFORMS)
    names = {platform_named(part.strip()) for part in text.split(",") if part.strip()}
    if not names:
        raise ValueError("no platform named")
    return tuple(key for key in PLATFORMS if key in names)


def missing_compiler(name: str) -> str | None:
    """None if the compiler of platform ``name`` is on PATH, else the one line that says what to install."""
    p = PLATFORMS[name]
    if shutil.which(p.compiler):
        return None
    return f"{name} binaries skipped: {p.compiler} not found (Debian package {p.package}: apt-get install {p.package})"


# what add_binaries builds; set by targets() for the FMU builds inside it
_selected: tuple[str, ...] = (HOST_PLATFORM,)


@contextlib.contextmanager
def targets(names: Sequence[str], report=None) -> Iterator[tuple[str, ...]]:
    """FMU builds inside this block carry binaries for ``names`` (PLATFORMS
    keys), less those whose compiler is missing: one line each to ``report``
    (default stderr).  The host's linux64 is always built (validation and the
    project's own runs load it).  Yields the platforms that will be built."""
    global _selected
    report = report or (lambda line: print(line, file=sys.stderr))
    chosen = [HOST_PLATFORM]
    for name in names:
        if name == HOST_PLATFORM:
            continue
        line = missing_compiler(name)
        if line is None:
            chosen.append(name)
        else:
            report(line)
    previous, _selected = _selected, tuple(chosen)
    try:
        yield _selected
    finally:
        _selected = previous


def compile_command(name: str, sources_dir: Path, output: Path) -> list[str]:
    """The command that builds platform ``name``'s binary from ``sources_dir/all.c`` alone."""
    from fmu_src.fmi.build import STRICT_FLAGS, UNITY_FILE
    p = PLATFORMS[name]
    return [p.compiler, "-shared", *CROSS_FLAGS, *STRICT_FLAGS, *p.compile_flags, "-I", str(sources_dir),
            str(sources_dir / UNITY_FILE), "-o", str(output), *p.link_flags]


# Apple's cc builds both Mac architectures into one file; FMI 2.0 has one folder for them
_MACOS_ARCHES = ("-arch", "x86_64", "-arch", "arm64")


def macos_command(identifier: str) -> str:
    """The one shell command that builds the FMI 2.0 macOS binary of an FMU,
    run in its unzipped folder (docs/platforms.md): the flags of the other
    platforms' builds, on the same sources/all.c."""
    from fmu_src.fmi.build import STRICT_FLAGS, UNITY_FILE
    folder = f"binaries/{binary_folder('x86_64', 'darwin', 2)}"
    return " ".join([f"mkdir -p {folder} &&", "cc", "-shared", *_MACOS_ARCHES, *CROSS_FLAGS, *STRICT_FLAGS,
                     *PLATFORMS[HOST_PLATFORM].compile_flags, "-I", "sources", f"sources/{UNITY_FILE}",
                     "-o", f"{folder}/{identifier}.dylib", "-lm"])


def dependencies(name: str, binary: Path) -> list[str]:
    """The shared libraries (ELF NEEDED) or DLLs (PE imports) ``binary`` of platform ``name`` loads."""
    p = PLATFORMS[name]
    listing = subprocess.run([*p.dependency_tool, str(binary)], capture_output=True, text=True, check=True).stdout
    pattern = r"DLL Name:\s*(\S+)" if p.system == "windows" else r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]"
    return re.findall(pattern, listing)


def add_binaries(staging: Path, identifier: str, sources_dir: Path, fmi_version: int | str = 2) -> list[Path]:
    """Compile ``sources_dir/all.c`` for every selected platform but the host's
    into ``staging/binaries/<folder>/<identifier><suffix>``; returns the binaries.
    A binary that needs more than its platform's C runtime and libm raises."""
    built = []
    for name in _selected:
        if name == HOST_PLATFORM:
            continue
        p = PLATFORMS[name]
        output = staging / "binaries" / binary_folder(p.arch, p.system, fmi_version) / (identifier + p.suffix)
        output.parent.mkdir(parents=True, exist_ok=True)
        command = compile_command(name, sources_dir, output)
        completed = subprocess.run(command, capture_output=True, text=True)
        if completed.returncode != 0:
            raise RuntimeError(f"compiling {identifier} for {name} failed:\n{' '.join(command)}\n{completed.stderr}")
        extra = sorted(set(dependencies(name, output)) - p.allowed_dependencies)
        if extra:
            raise RuntimeError(f"{identifier} for {name} depends on {', '.join(extra)} "
                               f"(allowed: {', '.join(sorted(p.allowed_dependencies))})")
        built.append(output)
    return built
