"""Build-time helpers shared by the project's pythonfmu FMUs (controller, multibody plant).

pythonfmu 0.7 packs binaries for every platform it ships, though the FMU's
resources (compiled update, vendored code) were made for this one only: the
builds keep just this platform's binary folder."""
from __future__ import annotations

import platform
import zipfile
from pathlib import Path

PYTHONFMU_PLATFORMS = {"Linux": "linux64", "Windows": "win64"}


def this_platform(error=RuntimeError) -> str:
    """FMI platform folder of this machine's pythonfmu binary; ``error`` is raised if there is none."""
    name = PYTHONFMU_PLATFORMS.get(platform.system())
    if name is None:
        raise error(f"pythonfmu has no binary for {platform.system()}")
    return name


def keep_only_platform(fmu_path: Path, platform_folder: str) -> None:
    """Rewrite the FMU without the binaries/ folders of other platforms."""
    kept = fmu_path.with_suffix(".tmp")
    with zipfile.ZipFile(fmu_path) as source, zipfile.ZipFile(kept, "w", zipfile.ZIP_DEFLATED) as target:
        for item in source.infolist():
            parts = item.filename.split("/")
            if parts[0] == "binaries" and len(parts) > 2 and parts[1] != platform_folder:
                continue
            target.writestr(item, source.read(item.filename))
    kept.replace(fmu_path)
