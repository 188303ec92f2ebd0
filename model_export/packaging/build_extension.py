"""Build the Blender extension zip: ``python -m model_export.packaging.build_extension --out DIR``.

The zip holds, at its root, ``blender_manifest.toml`` and the add-on package (the contents of
``couch_addon/``: ``__init__.py``, ``core/``, ``blender/``, ``weights/``), plus ``wheels/`` with the
bundled trimesh, xatlas and threadpoolctl wheels for every platform the manifest lists. numpy comes from Blender and is
never bundled.

* The repository's ``blender_manifest.toml`` holds no generated entries; the zip's copy is that file with
  one ``wheels = [...]`` line added (the wheel files actually bundled). Versions are the pins of
  ``pyproject.toml``, platforms those of the manifest: one source of truth each.
* Wheels come from ``pip download --no-deps --only-binary=:all:`` for each Python the admitted Blender
  releases embed (``PYTHON_VERSIONS``: cp311 for 4.4 to 5.0, cp313 for 5.1) and each platform, into a
  cache folder (``$COUCH_WHEEL_CACHE``, else ``$XDG_CACHE_HOME/couch_wheels``, else
  ``~/.cache/couch_wheels``); pip is not run at all when the cache already holds every wheel.
  ``--wheels DIR`` takes wheels from DIR only (offline) and fails, naming them, if any is missing.
* No ``__pycache__``, tests, ``.pyc`` or dot-files go in. Entries are sorted and dated 1980-01-01, so the same
  inputs give a byte-identical zip.
* When the bpy module is installed, the zip is checked by Blender's own validator (``blender_ext.py
  validate`` with Blender's tag list, what ``blender --command extension validate`` runs).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import subprocess
import sys
import tomllib
import zipfile
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE_DIR = ROOT / "couch_addon"
MANIFEST = ROOT / "blender_manifest.toml"
PYPROJECT = ROOT / "pyproject.toml"

BUNDLED = ("trimesh", "xatlas", "threadpoolctl")
# The Pythons wheels are bundled for: Blender 4.4 to 5.0 embed 3.11, Blender 5.1 embeds 3.13. Blender
# installs the wheels of its own Python from the zip (and refuses an extension with none for it).
PYTHON_VERSIONS = ("3.11", "3.13")
PYTHON_TAG = "cp311"          # the oldest: wheel_supports' default
# The Python each Blender release embeds (the VFX reference platform of its year); the manifest's
# [blender_version_min, blender_version_max) may only admit releases listed here on a PYTHON_VERSIONS one.
BLENDER_PYTHON = {(4, 4): "3.11", (4, 5): "3.11", (5, 0): "3.11", (5, 1): "3.13"}


def _tag(python_version: str) -> str:
    return "cp" + python_version.replace(".", "")
# Blender platform -> pip --platform tags of wheels it can load (Blender 4.4+ needs glibc 2.28 and
# macOS 11.2; pip expands a macOS tag to older macOS versions, but not manylinux_2_28 to older glibc).
PIP_PLATFORMS = {
    "linux-x64": ("manylinux_2_28_x86_64", "manylinux2014_x86_64"),
    "linux-arm64": ("manylinux_2_28_aarch64", "manylinux2014_aarch64"),
    "windows-x64": ("win_amd64",),
    "windows-arm64": ("win_arm64",),
    "macos-x64": ("macosx_11_0_x86_64",),
    "macos-arm64": ("macosx_11_0_arm64",),
}
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_SKIP_DIRS = {"__pycache__", "tests"}
_SKIP_SUFFIXES = (".pyc", ".pyo", ".blend1", ".zip")


class BuildError(RuntimeError):
    """The extension cannot be built (missing wheels, invalid manifest, failed download or validation)."""


def default_cache_dir() -> Path:
    """Where downloaded wheels are kept between builds."""
    if env := os.environ.get("COUCH_WHEEL_CACHE"):
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "couch_wheels"


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


def bundled_requirements(pyproject: Path = PYPROJECT) -> list[str]:
    """The ``name==version`` pins of the bundled packages, read from pyproject's dependencies."""
    deps = tomllib.loads(pyproject.read_text())["project"]["dependencies"]
    pins = {}
    for dep in deps:
        m = re.fullmatch(r"\s*([A-Za-z0-9_.-]+)\s*==\s*([A-Za-z0-9_.+!-]+)\s*", dep)
        if m:
            pins[_canonical(m.group(1))] = f"{m.group(1)}=={m.group(2)}"
    missing = [n for n in BUNDLED if _canonical(n) not in pins]
    if missing:
        raise BuildError(f"{pyproject}: no exact '==' pin for {', '.join(missing)}")
    return [pins[_canonical(n)] for n in BUNDLED]


def read_manifest(path: Path = MANIFEST) -> dict:
    """The repository manifest, checked to hold no generated entries and to list known platforms."""
    data = tomllib.loads(path.read_text())
    if "wheels" in data or "generated" in data.get("build", {}):
        raise BuildError(f"{path}: 'wheels' / [build.generated] are written by the build, remove them")
    unknown = [p for p in data.get("platforms", []) if p not in PIP_PLATFORMS]
    if unknown:
        raise BuildError(f"{path}: unknown platforms {unknown} (known: {sorted(PIP_PLATFORMS)})")
    if not data.get("platforms"):
        raise BuildError(f"{path}: list the supported 'platforms' (wheels are bundled per platform)")
    check_blender_range(data, path)
    return data


def _version(text: str) -> tuple[int, int, int]:
    parts = [int(x) for x in str(text).split(".")]
    return tuple((parts + [0, 0, 0])[:3])  # type: ignore[return-value]


def check_blender_range(data: dict, path: Path = MANIFEST) -> list[tuple[int, int]]:
    """The Blender releases the manifest admits, each checked to embed a Python the wheels are bundled
    for: a Blender on another Python refuses the extension (no wheel of its Python), so the manifest
    must stop below it with `blender_version_max` (exclusive). Raises BuildError."""
    if "blender_version_max" not in data:
        others = [v for v, py in BLENDER_PYTHON.items() if py not in PYTHON_VERSIONS]
        stop = min(others) if others else (max(BLENDER_PYTHON)[0], max(BLENDER_PYTHON)[1] + 1)
        raise BuildError(f"{path}: no blender_version_max: the bundled wheels are for Python "
                         f"{', '.join(PYTHON_VERSIONS)} and Blender {stop[0]}.{stop[1]} runs "
                         f"{'Python ' + BLENDER_PYTHON[stop] if stop in BLENDER_PYTHON else 'a Python not known here'}"
                         f"; set blender_version_max = \"{stop[0]}.{stop[1]}.0\"")
    lo, hi = _version(data["blender_version_min"]), _version(data["blender_version_max"])
    if hi <= lo:
        raise BuildError(f"{path}: blender_version_max {data['blender_version_max']} is not above "
                         f"blender_version_min {data['blender_version_min']}")
    admitted = [v for v in sorted(BLENDER_PYTHON) if lo < (*v, 99) and (*v, 0) < hi]
    wrong = [v for v in admitted if BLENDER_PYTHON[v] not in PYTHON_VERSIONS]
    if wrong:
        raise BuildError(f"{path}: Blender {wrong[0][0]}.{wrong[0][1]} runs Python {BLENDER_PYTHON[wrong[0]]}, "
                         f"not one of the wheels' {', '.join(PYTHON_VERSIONS)}: lower blender_version_max to "
                         f"{wrong[0][0]}.{wrong[0][1]}.0 (or bundle wheels for it)")
    newest = max(BLENDER_PYTHON)
    if hi > (newest[0], newest[1] + 1, 0):
        raise BuildError(f"{path}: blender_version_max {data['blender_version_max']} admits releases after "
                         f"{newest[0]}.{newest[1]} whose Python is not known here (BLENDER_PYTHON)")
    return admitted


def parse_wheel_name(filename: str) -> tuple[str, str, list[str], list[str], list[str]]:
    """(canonical name, version, python tags, abi tags, platform tags) of a wheel file name."""
    stem = Path(filename).name
    if not stem.endswith(".whl"):
        raise ValueError(f"not a wheel: {filename}")
    parts = stem[:-4].split("-")
    if len(parts) not in (5, 6):
        raise ValueError(f"not a wheel file name: {filename}")
    name, version, py, abi, plat = parts[0], parts[1], parts[-3], parts[-2], parts[-1]
    return _canonical(name), version, py.split("."), abi.split("."), plat.split(".")


def blender_platforms_of_tag(platform_tag: str) -> set[str]:
    """Blender platforms a wheel platform tag runs on (``{"any"}`` for pure wheels)."""
    tag = platform_tag.lower()
    if tag == "any":
        return {"any"}
    arch = {"x86_64": "x64", "amd64": "x64", "aarch64": "arm64", "arm64": "arm64"}
    if tag.startswith(("manylinux", "musllinux", "linux")):
        return {f"linux-{arch[a]}" for a in arch if tag.endswith("_" + a)}
    if tag.startswith("win"):
        return {f"windows-{arch[a]}" for a in arch if tag.endswith("_" + a)}
    if tag.startswith("macosx"):
        if tag.endswith("_universal2"):
            return {"macos-x64", "macos-arm64"}
        return {f"macos-{arch[a]}" for a in arch if tag.endswith("_" + a)}
    return set()


def wheel_supports(filename: str, platform: str, python_tag: str = PYTHON_TAG) -> bool:
    """Whether Blender's Python (``python_tag``) on ``platform`` can load this wheel."""
    _, _, pys, abis, plats = parse_wheel_name(filename)
    minor = int(python_tag[3:])  # cp311 -> 11
    pure = {"py3", f"py3{minor}"} & set(pys) and "none" in abis
    exact = python_tag in pys and {python_tag, "abi3", "none"} & set(abis)
    # The stable ABI: a cp3N-abi3 wheel loads in every CPython 3.M with M >= N.
    stable = "abi3" in abis and any(re.fullmatch(r"cp3(\d+)", p) and int(p[3:]) <= minor for p in pys)
    if not (pure or exact or stable):
        return False
    return any(p == "any" or platform in blender_platforms_of_tag(p) for p in plats)


def select_wheels(wheel_dir: Path, requirements: Sequence[str], platforms: Sequence[str],
                  pythons: Sequence[str] = PYTHON_VERSIONS) -> list[Path]:
    """One wheel per (requirement, platform, Python) from ``wheel_dir``, de-duplicated (a pure wheel
    serves all).

    Raises BuildError naming every (requirement, platform, Python) that has no wheel there."""
    have = sorted(Path(wheel_dir).glob("*.whl")) if Path(wheel_dir).is_dir() else []
    chosen: dict[str, Path] = {}
    missing = []
    for req in requirements:
        name, version = req.split("==")
        for platform in platforms:
            for py in pythons:
                fits = [w for w in have if parse_wheel_name(w.name)[:2] == (_canonical(name), version)
                        and wheel_supports(w.name, platform, _tag(py))]
                # Prefer a platform wheel over a pure one, then the file name, so the choice is stable.
                fits.sort(key=lambda w: ("any" in parse_wheel_name(w.name)[4], w.name))
                if fits:
                    chosen[fits[0].name] = fits[0]
                else:
                    missing.append(f"{req} for {platform}" + (f" (Python {py})" if len(pythons) > 1 else ""))
    if missing:
        raise BuildError(f"no wheel in {wheel_dir} for: " + "; ".join(missing))
    return [chosen[k] for k in sorted(chosen)]


def download_wheels(requirements: Sequence[str], platforms: Sequence[str], cache_dir: Path,
                    log: Callable[[str], object] = print) -> list[Path]:
    """The wheels for every (requirement, platform), downloaded by pip into ``cache_dir`` when missing."""
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    for platform in platforms:
        for py in PYTHON_VERSIONS:
            todo = []
            for req in requirements:
                try:
                    select_wheels(cache_dir, [req], [platform], [py])
                except BuildError:
                    todo.append(req)
            if not todo:
                continue
            log(f"downloading {' '.join(todo)} for {platform}, Python {py} into {cache_dir}")
            cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
                   "--python-version", py, "--implementation", "cp", "--abi", _tag(py),
                   *[a for tag in PIP_PLATFORMS[platform] for a in ("--platform", tag)],
                   "--dest", str(cache_dir), "--quiet", *todo]
            run = subprocess.run(cmd, capture_output=True, text=True)
            if run.returncode != 0:
                raise BuildError(f"pip download failed for {platform}, Python {py}:\n{run.stdout}{run.stderr}")
    return select_wheels(cache_dir, requirements, platforms)


def manifest_with_wheels(text: str, wheel_paths: Iterable[str]) -> str:
    """The manifest text with a top-level ``wheels = [...]`` line before its first table."""
    wheel_paths = list(wheel_paths)
    line = "wheels = [\n" + "".join(f'    "{w}",\n' for w in wheel_paths) + "]\n"
    lines = text.splitlines(keepends=True)
    at = next((i for i, s in enumerate(lines) if s.lstrip().startswith("[")), len(lines))
    block = ["# Added by model_export/packaging/build_extension.py: the bundled wheels.\n", line, "\n"]
    if at == len(lines) and lines and not lines[-1].endswith("\n"):
        lines[-1] += "\n"
    out = "".join(lines[:at] + block + lines[at:])
    if tomllib.loads(out).get("wheels") != wheel_paths:
        raise BuildError("could not add the wheels list to the manifest")
    return out


def package_files(package_dir: Path = PACKAGE_DIR) -> list[tuple[Path, str]]:
    """(file, zip path) for the package, sorted; no __pycache__, tests, compiled files or dot-files."""
    out = []
    for path in sorted(Path(package_dir).rglob("*")):
        rel = path.relative_to(package_dir)
        if any(part in _SKIP_DIRS or part.startswith(".") for part in rel.parts):
            continue
        if path.is_file() and not path.name.endswith(_SKIP_SUFFIXES) and not path.name.startswith("test_"):
            out.append((path, rel.as_posix()))
    if not any(rel == "__init__.py" for _, rel in out):
        raise BuildError(f"{package_dir} has no __init__.py")
    return out


def _write(zf: zipfile.ZipFile, arcname: str, data: bytes) -> None:
    info = zipfile.ZipInfo(arcname, date_time=_ZIP_DATE)
    info.external_attr = 0o644 << 16
    # Wheels and the npz are compressed already (Blender's own build stores wheels too).
    info.compress_type = zipfile.ZIP_STORED if arcname.endswith((".whl", ".npz")) else zipfile.ZIP_DEFLATED
    zf.writestr(info, data, compresslevel=9)


def blender_validator() -> tuple[Path, Path] | None:
    """(blender_ext.py, Blender's tags.py) from the installed bpy module, or None without bpy."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        return None
    for base in spec.submodule_search_locations:
        for scripts in sorted(Path(base).glob("*/scripts")):
            cli = scripts / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
            tags = scripts / "modules" / "_bpy_internal" / "extensions" / "tags.py"
            if cli.is_file() and tags.is_file():
                return cli, tags
    return None


def validate(path: Path) -> str:
    """Run Blender's extension validator on a zip or a folder; returns its output, raises BuildError on failure
    or when bpy (which ships the validator) is not installed."""
    found = blender_validator()
    if found is None:
        raise BuildError("Blender's validator not found: install the bpy module (pip install '.[blender]')")
    cli, tags = found
    run = subprocess.run([sys.executable, str(cli), "validate", str(path), "--valid-tags", str(tags)],
                         capture_output=True, text=True)
    out = (run.stdout + run.stderr).strip()
    if run.returncode != 0:
        raise BuildError(f"Blender's validator rejects {path}:\n{out}")
    return out


def build(out_dir: Path, wheels_dir: Path | None = None, cache_dir: Path | None = None,
          check: bool = True, log: Callable[[str], object] = print) -> Path:
    """Write ``<id>-<version>.zip`` into ``out_dir`` and return its path (see the module doc)."""
    text = MANIFEST.read_text()
    manifest = read_manifest(MANIFEST)
    reqs = bundled_requirements()
    platforms = list(manifest["platforms"])
    if wheels_dir is not None:
        wheels = select_wheels(Path(wheels_dir), reqs, platforms)
    else:
        wheels = download_wheels(reqs, platforms, cache_dir or default_cache_dir(), log=log)
    if any(parse_wheel_name(w.name)[0] == "numpy" for w in wheels):
        raise BuildError("numpy comes from Blender, it must not be bundled")
    broken = [str(w) for w in wheels if not zipfile.is_zipfile(w)]
    if broken:
        raise BuildError(f"not a valid wheel (delete it to download it again): {', '.join(broken)}")
    wheel_paths = [f"./wheels/{w.name}" for w in wheels]
    files = package_files()
    clash = [rel for _, rel in files if rel == "blender_manifest.toml" or rel.startswith("wheels/")]
    if clash:
        raise BuildError(f"package files clash with generated entries: {sorted(clash)}")

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{manifest['id']}-{manifest['version']}.zip"
    tmp = target.with_name("." + target.name)
    with zipfile.ZipFile(tmp, "w") as zf:
        _write(zf, "blender_manifest.toml", manifest_with_wheels(text, wheel_paths).encode())
        for path, rel in files:
            _write(zf, rel, path.read_bytes())
        for w in wheels:
            _write(zf, f"wheels/{w.name}", w.read_bytes())
    if check:
        try:
            validate(tmp)
        except BuildError:
            tmp.unlink()
            raise
    os.replace(tmp, target)
    return target


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model_export.packaging.build_extension", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="folder to write the zip into")
    parser.add_argument("--wheels", type=Path, default=None,
                        help="use the wheels in this folder only (offline); default: download into the cache")
    parser.add_argument("--cache", type=Path, default=None,
                        help=f"wheel cache folder (default {default_cache_dir()})")
    parser.add_argument("--no-validate", action="store_true",
                        help="skip Blender's validator (it needs the bpy module)")
    args = parser.parse_args(argv)
    check = not args.no_validate
    if check and blender_validator() is None:
        print("bpy is not installed: skipping Blender's validator", file=sys.stderr)
        check = False
    try:
        path = build(args.out, wheels_dir=args.wheels, cache_dir=args.cache, check=check)
    except BuildError as ex:
        print(f"error: {ex}", file=sys.stderr)
        return 1
    size = path.stat().st_size
    print(f"{path} {size} bytes ({size / 2**20:.1f} MiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
