"""The C importer of tests/c_driver/fmu_driver.c, shared by the tests of both native FMUs.

The driver is compiled against an FMU's own sources/ folder (its generated
model_config.h) and exercises the FMI API from C; the tests run it under
valgrind memcheck and against an AddressSanitizer build of the FMU."""
from __future__ import annotations

import subprocess
from pathlib import Path

from fmpy import read_model_description

DRIVER_SOURCE = Path(__file__).parent / "c_driver" / "fmu_driver.c"
SANITIZE = ["-fsanitize=address,undefined", "-fno-omit-frame-pointer", "-fno-sanitize-recover=all"]


def compile_driver(unzipdir: Path, output: Path, extra_flags=()) -> Path:
    subprocess.run(["gcc", "-g", "-O1", "-std=c99", "-D_POSIX_C_SOURCE=200809L", "-Wall", "-Wextra", "-Werror",
                    *extra_flags, "-I", str(unzipdir / "sources"), str(DRIVER_SOURCE), "-o", str(output),
                    "-ldl", "-lm"], check=True, capture_output=True, text=True)
    return output


def run_driver(command, timeout: float = 300) -> subprocess.CompletedProcess:
    completed = subprocess.run([str(c) for c in command], capture_output=True, text=True, timeout=timeout)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    assert " 0 failed" in completed.stdout
    return completed


def run_under_valgrind(unzipdir: Path, tmp_path: Path, model_identifier: str) -> None:
    driver = compile_driver(unzipdir, tmp_path / "fmu_driver")
    completed = run_driver(["valgrind", "--error-exitcode=3", "--leak-check=full",
                            "--errors-for-leak-kinds=definite,indirect,possible", driver,
                            unzipdir / "binaries" / "linux64" / f"{model_identifier}.so"])
    assert "ERROR SUMMARY: 0 errors" in completed.stderr or completed.stderr == ""


def run_with_address_sanitizer(unzipdir: Path, tmp_path: Path, model_identifier: str, compile_binary,
                               generated: list[str]) -> None:
    """Rebuild the FMU's binary from its sources/ with ASan + UBSan (-O0 keeps the
    large generated files quick to compile) and run the driver on it."""
    library = tmp_path / f"{model_identifier}_asan.so"
    c_files = read_model_description(unzipdir).buildConfigurations[0].sourceFileSets[0].sourceFiles
    compile_binary(unzipdir / "sources", c_files, library, [*SANITIZE, "-g", "-O0"], generated=generated)
    driver = compile_driver(unzipdir, tmp_path / "fmu_driver_asan", SANITIZE)
    run_driver([driver, library])
