"""The native FMUs on Windows and 64-bit ARM Linux: binaries of three platforms in one zip.

Both native FMUs, in their FMI 2.0 and FMI 3.0 editions, are built with every
cross compiler present (fmu_src/fmi/platforms.py); the C host
tests/c_host/native_loop_host.c, compiled for each platform and FMI version
(-DFMI_VERSION), loads them from the unzipped FMUs and runs Fig. 13 (NMPC)
and Fig. 12 (NSLQC, q_theta = 1e8): natively, under wine (win64) and under
qemu-user (aarch64-linux).  Each platform's loop must match the same
edition's x86-64 Linux loop: theta within 1e-10 rad, u within 1e-7 of its
peak over the run, the same fallbacks and control_lost; the FMI 3.0 x86-64
Linux loop must match the FMI 2.0 one within 1e-12 rad (same numerics).  The
default suite runs 1 s of each loop; ``-m slow`` the paper's 10 s (.ci/run).
"""
from __future__ import annotations

import csv
import dataclasses
import os
import re
import shutil
import subprocess
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
from fmpy import read_model_description

import build_fmu
from fmu_src.fmi import platforms
from tests.system_deps import require_program

HOST_SOURCE = Path(__file__).resolve().parent / "c_host" / "native_loop_host.c"
PLANT, CONTROLLER = "SnakePassiveJoint", "RollingControllerNative"
PLANT_VRS = ("theta", "psi0", "dtheta", "dpsi0", "u", "s_h")
CONTROLLER_VRS = ("theta", "psi0", "dtheta", "dpsi0", "u", "s_h", "solve_time", "fallbacks", "control_lost")
SCENARIOS = {  # harness/paper/report.py CASES: Fig. 13's NMPC, Fig. 12's NSLQC with q_theta = 1e8
    "nmpc_fig13": dict(mode=1, horizon=1.0, alpha=1.0, terminal_weight=0.0,
                       q_theta=1e5, q_psi0=2e5, q_dtheta=5e3, q_dpsi0=1.0, r=1.0),
    "nslqc_q1e8": dict(mode=0, q_theta=1e8, q_psi0=1.0, q_dtheta=1.0, q_dpsi0=1.0, r=1.0),
}
DT = 1e-3
T_SHORT, T_PAPER = 1.0, 10.0
THETA_TOLERANCE = 1e-10  # rad
U_RELATIVE_TOLERANCE = 1e-7
CROSS = ("win64", "aarch64-linux")
# what runs a program of each platform here: (programs, Debian package)
RUNNERS = {"win64": (("wine64", "wine"), "wine64"), "aarch64-linux": (("qemu-aarch64",), "qemu-user")}
FMI_VERSIONS = (2, 3)
FMI3_THETA_TOLERANCE = 1e-12  # rad: the 3.0 edition runs the 2.0 edition's numerics
FMPY_HEADERS = Path(fmpy.__file__).parent / "c-code"  # the standard's headers


def standard_functions(fmi_version: int) -> set[str]:
    """Every function fmi<N>Functions.h declares (ME, CS and, for 3.0, Scheduled Execution)."""
    header = (FMPY_HEADERS / f"fmi{fmi_version}Functions.h").read_text()
    functions = set(re.findall(rf"^\s*FMI{fmi_version}_Export\s+\w+TYPE\s+(fmi{fmi_version}\w+);", header, re.M))
    assert len(functions) == {2: 44, 3: 75}[fmi_version], len(functions)  # the header was parsed
    return functions


def folder(name: str, fmi_version: int) -> str:
    """The binaries/ folder of platform ``name`` (a PLATFORMS key) in an edition."""
    p = platforms.PLATFORMS[name]
    return platforms.binary_folder(p.arch, p.system, fmi_version)


def runner(name: str) -> str:
    """The emulator that runs programs of platform ``name`` here (skip/fail naming its package)."""
    programs, package = RUNNERS[name]
    found = next((shutil.which(p) for p in programs if shutil.which(p)), None)
    return found or require_program(programs[0], package)


def require_platform(name: str) -> None:
    """Skip (fresh machine) or fail (CI) unless the compiler of ``name`` is installed."""
    p = platforms.PLATFORMS[name]
    require_program(p.compiler, p.package)


@pytest.fixture(scope="module")
def editions(tmp_path_factory):
    """{FMI version: {identifier: FMU path}}, built with every platform whose compiler is present."""
    out = tmp_path_factory.mktemp("platform_fmus")
    for which in ("plant", "native-controller"):  # default --platforms: all present; --fmi-version 2,3
        build_fmu.main(["--out", str(out), "--only", which, "--fmi-version", ",".join(map(str, FMI_VERSIONS))])
    return {version: {identifier: build_fmu.edition_folder(out, version) / f"{identifier}.fmu"
                      for identifier in (PLANT, CONTROLLER)} for version in FMI_VERSIONS}


@pytest.fixture(scope="module")
def fmus(editions):
    """{identifier: FMU path} of the FMI 2.0 edition."""
    return editions[2]


@pytest.fixture(scope="module")
def unzipped_editions(editions, tmp_path_factory):
    """{FMI version: {identifier: unzipped FMU folder}}."""
    root = tmp_path_factory.mktemp("platform_unzipped")
    dirs = {}
    for version, paths in editions.items():
        for identifier, path in paths.items():
            with zipfile.ZipFile(path) as archive:
                archive.extractall(root / f"fmi{version}" / identifier)
            dirs.setdefault(version, {})[identifier] = root / f"fmi{version}" / identifier
    return dirs


@pytest.fixture(scope="module")
def unzipped(unzipped_editions):
    """{identifier: unzipped FMU folder} of the FMI 2.0 edition."""
    return unzipped_editions[2]


def _binary(unzipdir: Path, name: str, identifier: str, fmi_version: int = 2) -> Path:
    return unzipdir / "binaries" / folder(name, fmi_version) / (identifier + platforms.PLATFORMS[name].suffix)


# ---------------------------------------------------------------------------
# the zip: folders, dependencies, exports
# ---------------------------------------------------------------------------

def test_binary_folders_follow_the_fmi_versions():
    assert [platforms.binary_folder(p.arch, p.system, 2) for p in platforms.PLATFORMS.values()] == \
        ["linux64", "win64", "aarch64-linux"]
    assert [platforms.binary_folder(p.arch, p.system, 3) for p in platforms.PLATFORMS.values()] == \
        ["x86_64-linux", "x86_64-windows", "aarch64-linux"]
    assert platforms.binary_folder("x86_64", "darwin", 2) == "darwin64"
    assert platforms.parse_platforms("x86_64-windows, linux64") == ("linux64", "win64")
    with pytest.raises(ValueError, match="unknown platform 'win32'"):
        platforms.parse_platforms("win32")


@pytest.mark.parametrize("fmi_version", FMI_VERSIONS)
@pytest.mark.parametrize("identifier", [PLANT, CONTROLLER])
@pytest.mark.parametrize("name", platforms.PLATFORMS)
def test_binary_needs_only_the_c_runtime_and_libm(unzipped_editions, identifier, name, fmi_version):
    require_platform(name)
    binary = _binary(unzipped_editions[fmi_version][identifier], name, identifier, fmi_version)
    assert binary.is_file(), f"{binary} missing from the FMI {fmi_version} {identifier}.fmu"
    p = platforms.PLATFORMS[name]
    require_program(p.dependency_tool[0], "binutils" if name == "linux64" else p.package)
    assert set(platforms.dependencies(name, binary)) == p.allowed_dependencies


def _exports(name: str, binary: Path) -> set[str]:
    if name == "win64":
        listing = subprocess.run(["x86_64-w64-mingw32-objdump", "-p", str(binary)], capture_output=True,
                                 text=True, check=True).stdout
        table = listing.split("[Ordinal/Name Pointer] Table", 1)[1].split("\n\n", 1)[0]
        return set(re.findall(r"\]\s+(\S+)", table))
    nm = {"linux64": "nm", "aarch64-linux": "aarch64-linux-gnu-nm"}[name]
    listing = subprocess.run([nm, "-D", "--defined-only", str(binary)], capture_output=True, text=True,
                             check=True).stdout
    return {line.split()[-1] for line in listing.splitlines() if line.strip()}


@pytest.mark.parametrize("fmi_version", FMI_VERSIONS)
@pytest.mark.parametrize("identifier", [PLANT, CONTROLLER])
@pytest.mark.parametrize("name", platforms.PLATFORMS)
def test_binary_exports_exactly_the_standards_functions(unzipped_editions, identifier, name, fmi_version):
    require_platform(name)
    exported = _exports(name, _binary(unzipped_editions[fmi_version][identifier], name, identifier, fmi_version))
    functions = {s for s in exported if s.startswith("fmi")}
    assert functions == standard_functions(fmi_version)
    # ELF lists the C library's version symbols too; nothing of the model
    assert not [s for s in exported - functions if not s.startswith(("GLIBC", "_"))], exported - functions


# GCC cannot align the Win64 stack to 32 bytes (GCC bug 54412): an aligned AVX
# (ymm) load or store on a stack slot faults there at random.  The AVX copy of
# the controller's update (core.codegen.DISPATCH_AVX) must use none.
_ALIGNED_YMM_STACK = re.compile(r"vmov(?:apd|aps|dqa)\s+(?:%ymm\d+,\s*-?(?:0x[0-9a-f]+)?\(%r[sb]p\)|"
                                r"-?(?:0x[0-9a-f]+)?\(%r[sb]p\),\s*%ymm\d+)")


@pytest.mark.parametrize("fmi_version", FMI_VERSIONS)
@pytest.mark.parametrize("identifier", [PLANT, CONTROLLER])
def test_win64_binary_has_no_aligned_avx_stack_access(unzipped_editions, identifier, fmi_version):
    require_platform("win64")
    binary = _binary(unzipped_editions[fmi_version][identifier], "win64", identifier, fmi_version)
    listing = subprocess.run(["x86_64-w64-mingw32-objdump", "-d", str(binary)],
                             capture_output=True, text=True, check=True).stdout
    assert "%ymm" in listing or identifier == PLANT  # the controller has its AVX copy: the check looks at it
    assert _ALIGNED_YMM_STACK.findall(listing) == []


@pytest.mark.parametrize("identifier", [PLANT, CONTROLLER])
def test_unity_source_builds_warning_free_under_clang(unzipped, identifier):
    """sources/all.c as shipped, the strict flags and nothing else (no -Wno-...).
    gcc, mingw-w64 and aarch64-linux-gnu-gcc compile the same file with the same
    flags, -Werror included, in the build itself (platforms.compile_command; gcc:
    the documented source build below)."""
    require_program("clang", "clang")
    sources = unzipped[identifier] / "sources"
    completed = subprocess.run(["clang", "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-fsyntax-only",
                                "-I", str(sources), str(sources / "all.c")], capture_output=True, text=True)
    assert completed.returncode == 0, completed.stderr[-4000:]
    assert {"-Wall", "-Wextra", "-Wpedantic", "-Werror"} <= set(platforms.compile_command("win64", sources, Path("x")))


# every OS difference sits in fmu_platform.h (macOS builds the same sources
# unchanged); compiler tests (__GNUC__, _MSC_VER: warning pragmas) may be anywhere
_OS_SPECIFIC = re.compile(r"\b(_WIN32|_WIN64|__linux__|__APPLE__|__MINGW32__|clock_gettime|"
                          r"QueryPerformance\w*|CLOCK_\w+|_POSIX_C_SOURCE|windows\.h|unistd\.h|dlfcn\.h|"
                          r"pthread\w*|sys/\w+\.h)\b")


@pytest.mark.parametrize("identifier", [PLANT, CONTROLLER])
def test_os_specific_code_only_in_the_platform_header(unzipped, identifier):
    sources = unzipped[identifier] / "sources"
    found = {}
    for path in sorted(sources.iterdir()):
        if path.name in (platforms.PLATFORM_HEADER.name, "fmi2Functions.h", "fmi2TypesPlatform.h",
                         "fmi2FunctionTypes.h"):  # the standard's headers: FMI2_Export per platform
            continue
        hits = sorted(set(_OS_SPECIFIC.findall(path.read_text())))
        if hits:
            found[path.name] = hits
    assert found == {}


# ---------------------------------------------------------------------------
# the closed loop on each platform
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def hosts(tmp_path_factory):
    """{(FMI version, platform): the C host compiled for it}, for the platforms whose compiler is present."""
    out = tmp_path_factory.mktemp("platform_hosts")
    built = {}
    for name, p in platforms.PLATFORMS.items():
        if platforms.missing_compiler(name) is not None:
            continue
        link = ["-lm"] if p.system == "windows" else ["-ldl", "-lm"]
        for version in FMI_VERSIONS:
            binary = out / f"native_loop_host_fmi{version}_{name}{'.exe' if p.system == 'windows' else ''}"
            subprocess.run([p.compiler, "-O2", "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror",
                            f"-DFMI_VERSION={version}", "-I", str(FMPY_HEADERS), str(HOST_SOURCE), "-o", str(binary),
                            *link], check=True, capture_output=True, text=True)
            built[version, name] = binary
    return built


@pytest.fixture(scope="module")
def wine_prefix(tmp_path_factory):
    """A wine prefix of this test run's own (the first program run creates it)."""
    return tmp_path_factory.mktemp("wineprefix")


def _host_path(name: str, path: Path) -> str:
    """A path as the host program on that platform sees it (wine: drive Z: is /)."""
    return "Z:" + str(path).replace("/", "\\") if name == "win64" else str(path)


def run_loop(name, hosts, unzipped, scenario, t_end, out_dir, wine_prefix=None, plant_dir=None,
             controller_dir=None, fmi_version=2) -> dict[str, np.ndarray]:
    """Run the C host of platform ``name`` and FMI version ``fmi_version`` on
    one scenario (``unzipped``: that edition's folders); the CSV columns."""
    plant_dir = plant_dir or unzipped[PLANT]
    controller_dir = controller_dir or unzipped[CONTROLLER]
    plant_md, controller_md = read_model_description(str(plant_dir)), read_model_description(str(controller_dir))
    plant_refs = {v.name: v.valueReference for v in plant_md.modelVariables}
    controller_vars = {v.name: v for v in controller_md.modelVariables}
    assert plant_md.fmiVersion.startswith(str(fmi_version)) and controller_md.fmiVersion.startswith(str(fmi_version))
    parameters = [f"{'i' if controller_vars[k].type in ('Integer', 'Int32') else 'r'}:"
                  f"{controller_vars[k].valueReference}={v!r}" for k, v in SCENARIOS[scenario].items()]
    csv_path = out_dir / f"{scenario}_fmi{fmi_version}_{name}_{t_end:g}s.csv"
    command = [str(hosts[fmi_version, name]), _host_path(name, plant_dir), plant_md.guid,
               _host_path(name, controller_dir), controller_md.guid, repr(t_end), repr(DT), _host_path(name, csv_path),
               ",".join(str(plant_refs[n]) for n in PLANT_VRS),
               ",".join(str(controller_vars[n].valueReference) for n in CONTROLLER_VRS), *parameters]
    env = dict(os.environ)
    if name == "win64":
        env.update(WINEPREFIX=str(wine_prefix), WINEDEBUG="-all")
        command = [runner(name), *command]
    elif name == "aarch64-linux":
        command = [runner(name), "-L", "/usr/aarch64-linux-gnu", *command]
    run = subprocess.run(command, env=env, capture_output=True, text=True, timeout=1800)
    assert run.returncode == 0, f"FMI {fmi_version} {folder(name, fmi_version)} {scenario}: exit {run.returncode}\n{run.stdout}\n{run.stderr[-3000:]}"
    assert f"platform={folder(name, fmi_version)} " in run.stdout, run.stdout
    with open(csv_path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    return {key: np.array([float(row[key]) for row in rows]) for key in rows[0]}


@dataclasses.dataclass(frozen=True)
class Difference:
    max_abs_theta: float  # rad
    max_rel_u: float      # max |du| / max |u|


def compare(reference: dict, other: dict) -> Difference:
    """The gap of ``other`` to ``reference``; raises on a different time grid or counters."""
    np.testing.assert_array_equal(other["t"], reference["t"])
    np.testing.assert_array_equal(other["fallbacks"], reference["fallbacks"])
    np.testing.assert_array_equal(other["control_lost"], reference["control_lost"])
    # relative to the command's peak: pointwise, u's zero crossings would divide by ~0
    u_scale = float(np.max(np.abs(reference["u"])))
    return Difference(float(np.max(np.abs(other["theta"] - reference["theta"]))),
                      float(np.max(np.abs(other["u"] - reference["u"])) / u_scale))


def _check_platform(name, hosts, unzipped_editions, wine_prefix, tmp_path, t_end, fmi_version):
    require_platform(name)
    runner(name)
    unzipped = unzipped_editions[fmi_version]
    for scenario in SCENARIOS:
        reference = run_loop("linux64", hosts, unzipped, scenario, t_end, tmp_path, fmi_version=fmi_version)
        other = run_loop(name, hosts, unzipped, scenario, t_end, tmp_path, wine_prefix, fmi_version=fmi_version)
        gap = compare(reference, other)
        print(f"FMI {fmi_version} {folder(name, fmi_version)} {scenario} {t_end:g} s: "
              f"max |dtheta| = {gap.max_abs_theta:.3g} rad, "
              f"max relative du = {gap.max_rel_u:.3g}, fallbacks {int(other['fallbacks'][-1])}, "
              f"control_lost {int(other['control_lost'][-1])}")
        assert gap.max_abs_theta <= THETA_TOLERANCE and gap.max_rel_u <= U_RELATIVE_TOLERANCE, (scenario, gap)
        if SCENARIOS[scenario]["mode"] == 1:
            # the step timer is not tick-quantised (Windows' thread CPU time ticks every 15.6 ms)
            zero_share = float(np.mean(other["solve_time"] == 0.0))
            assert zero_share < 0.01 and np.all(other["solve_time"] >= 0.0), zero_share


@pytest.mark.parametrize("fmi_version", FMI_VERSIONS)
@pytest.mark.parametrize("name", CROSS)
def test_closed_loop_matches_x86_64_linux(name, fmi_version, hosts, unzipped_editions, wine_prefix, tmp_path):
    _check_platform(name, hosts, unzipped_editions, wine_prefix, tmp_path, T_SHORT, fmi_version)


@pytest.mark.slow
@pytest.mark.parametrize("fmi_version", FMI_VERSIONS)
@pytest.mark.parametrize("name", CROSS)
def test_closed_loop_matches_x86_64_linux_over_the_papers_10_s(name, fmi_version, hosts, unzipped_editions,
                                                                wine_prefix, tmp_path):
    _check_platform(name, hosts, unzipped_editions, wine_prefix, tmp_path, T_PAPER, fmi_version)


def _check_fmi3_against_fmi2(hosts, unzipped_editions, tmp_path, t_end):
    for scenario in SCENARIOS:
        fmi2 = run_loop("linux64", hosts, unzipped_editions[2], scenario, t_end, tmp_path, fmi_version=2)
        fmi3 = run_loop("linux64", hosts, unzipped_editions[3], scenario, t_end, tmp_path, fmi_version=3)
        gap = compare(fmi2, fmi3)
        print(f"FMI 3.0 x86_64-linux vs FMI 2.0 linux64 {scenario} {t_end:g} s: "
              f"max |dtheta| = {gap.max_abs_theta:.3g} rad, max relative du = {gap.max_rel_u:.3g}")
        assert gap.max_abs_theta <= FMI3_THETA_TOLERANCE and gap.max_rel_u <= U_RELATIVE_TOLERANCE, (scenario, gap)


def test_fmi3_closed_loop_matches_fmi2(hosts, unzipped_editions, tmp_path):
    _check_fmi3_against_fmi2(hosts, unzipped_editions, tmp_path, T_SHORT)


@pytest.mark.slow
def test_fmi3_closed_loop_matches_fmi2_over_the_papers_10_s(hosts, unzipped_editions, tmp_path):
    _check_fmi3_against_fmi2(hosts, unzipped_editions, tmp_path, T_PAPER)


# ---------------------------------------------------------------------------
# building: a missing cross compiler, a source build from the zip alone
# ---------------------------------------------------------------------------

def test_a_missing_cross_compiler_is_one_line_and_the_fmu_is_still_built(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(platforms.PLATFORMS, "win64",
                        dataclasses.replace(platforms.PLATFORMS["win64"], compiler="no-such-mingw-gcc"))
    build_fmu.main(["--out", str(tmp_path), "--only", "plant", "--platforms", "linux64,win64"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == ["win64 binaries skipped: no-such-mingw-gcc not found "
                     "(Debian package mingw-w64: apt-get install mingw-w64)"]
    with zipfile.ZipFile(tmp_path / f"{PLANT}.fmu") as archive:
        binaries = sorted(n for n in archive.namelist() if n.startswith("binaries/"))
    assert binaries == [f"binaries/linux64/{PLANT}.so"]


def _sources_only(fmu: Path, into: Path) -> Path:
    """The FMU without its binaries (what a source-only importer starts from)."""
    with zipfile.ZipFile(fmu) as archive:
        for member in archive.namelist():
            if not member.startswith("binaries/"):
                archive.extract(member, into)
    return into


def _as_on_linux(macos_command: str) -> str:
    """The documented macOS command for this machine: its folder and suffix, no Mac architectures."""
    linux = macos_command.replace(" ".join(platforms._MACOS_ARCHES) + " ", "")
    linux = linux.replace("binaries/darwin64", "binaries/linux64").replace(".dylib", ".so")
    assert linux != macos_command and "-arch" not in linux
    return linux


def test_the_macos_command_is_documented():
    text = (Path(__file__).resolve().parents[1] / "docs" / "platforms.md").read_text()
    for identifier in (PLANT, CONTROLLER):
        assert platforms.macos_command(identifier) in text


def test_documented_source_build_gives_the_shipped_loop(fmus, unzipped, hosts, tmp_path):
    """docs/platforms.md's macOS command, on Linux (cc, linux64, .so), in the
    zip's files without binaries/ builds a binary of each FMU that runs the
    loop exactly as the shipped binaries do."""
    rebuilt = {}
    for identifier, fmu in fmus.items():
        unzipdir = _sources_only(fmu, tmp_path / identifier)
        completed = subprocess.run(_as_on_linux(platforms.macos_command(identifier)), shell=True, cwd=unzipdir,
                                   capture_output=True, text=True)
        assert completed.returncode == 0, completed.stderr[-4000:]
        assert _binary(unzipdir, "linux64", identifier).is_file()
        rebuilt[identifier] = unzipdir
    for scenario in SCENARIOS:
        shipped = run_loop("linux64", hosts, unzipped, scenario, T_SHORT, tmp_path)
        source_built = run_loop("linux64", hosts, unzipped, scenario, T_SHORT, tmp_path / CONTROLLER,
                                plant_dir=rebuilt[PLANT], controller_dir=rebuilt[CONTROLLER])
        gap = compare(shipped, source_built)
        assert gap.max_abs_theta == 0.0 and gap.max_rel_u == 0.0, (scenario, gap)


def test_fmpy_builds_the_plant_from_its_sources(fmus, tmp_path, monkeypatch):
    """fmpy.build.build_platform_binary (CMake, the SourceFiles of the model description)."""
    from fmpy.build import build_platform_binary
    from fmpy import simulate_fmu
    import sys
    cmake_dir = Path(sys.executable).parent  # fmpy's cmake dependency installs its program here
    monkeypatch.setenv("PATH", f"{cmake_dir}{os.pathsep}{os.environ.get('PATH', '')}")
    require_program("cmake", "cmake")
    unzipdir = _sources_only(fmus[PLANT], tmp_path / "plant")
    build_dir = tmp_path / "cmake_build"
    build_dir.mkdir()
    build_platform_binary(unzipdir.resolve(), build_dir=build_dir.resolve())
    assert _binary(unzipdir, "linux64", PLANT).is_file()
    result = simulate_fmu(str(unzipdir), fmi_type="CoSimulation", stop_time=0.2, output=["theta"])
    shipped = simulate_fmu(str(fmus[PLANT]), fmi_type="CoSimulation", stop_time=0.2, output=["theta"])
    np.testing.assert_array_equal(result["theta"], shipped["theta"])
