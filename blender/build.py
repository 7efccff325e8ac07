"""Zip the add-on into an installable Blender extension: `python blender/build.py [OUT_DIR]`."""

import sys
import zipfile
from pathlib import Path

SOURCE = Path(__file__).with_name("heatskin_blender")


def build(out_dir: Path) -> Path:
    version = next(
        line.split('"')[1]
        for line in (SOURCE / "blender_manifest.toml").read_text().splitlines()
        if line.startswith("version")
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"heatskin_blender-{version}.zip"
    with zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as archive:
        for path in sorted(SOURCE.glob("*")):
            if path.suffix in (".py", ".toml"):
                archive.write(path, path.name)
    return target


if __name__ == "__main__":
    print(build(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("dist")))
