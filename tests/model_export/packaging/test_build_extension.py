"""The extension zip: its layout, Blender's own validator, and a real install/enable/disable in a clean bpy.

Every Blender session runs in its own ``.venv/bin/python`` process (bpy can be imported once per process)
with ``BLENDER_USER_RESOURCES`` in a temp dir and its working directory outside the repository. Wheels are
downloaded once into the build's cache (``~/.cache/couch_wheels`` or ``$COUCH_WHEEL_CACHE``), so reruns
are offline.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import re
import subprocess
import sys
import textwrap
import tomllib
import types
import zipfile
from pathlib import Path

import pytest

from model_export.packaging import build_extension as bx

ROOT = Path(__file__).resolve().parents[3]
PKG = ROOT / "couch_addon"
EXT_ID = "couch_chair_interactions"
MODULE = f"bl_ext.user_default.{EXT_ID}"
HAS_BPY = importlib.util.find_spec("bpy") is not None
needs_bpy = pytest.mark.skipif(not HAS_BPY, reason="the bpy module (Blender as a Python module) is not installed")


def _env(user_resources: Path | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if user_resources is not None:
        env["BLENDER_USER_RESOURCES"] = str(user_resources)
    return env


def _build(out: Path, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "model_export.packaging.build_extension", "--out", str(out), *args],
                          cwd=ROOT, capture_output=True, text=True, env=env or _env(), timeout=300)


def _run_blender(script: str, tmp: Path, user: Path, *args: str) -> dict:
    """Run ``script`` in a fresh bpy process; it prints ``RESULT:<json>``."""
    path = tmp / f"session_{len(list(tmp.glob('session_*.py')))}.py"
    path.write_text(textwrap.dedent(script))
    run = subprocess.run([sys.executable, str(path), *args], cwd=tmp, capture_output=True, text=True,
                         env=_env(user), timeout=300)
    lines = [s for s in run.stdout.splitlines() if s.startswith("RESULT:")]
    assert run.returncode == 0 and lines, f"rc={run.returncode}\n{run.stdout[-4000:]}\n{run.stderr[-4000:]}"
    return json.loads(lines[-1][len("RESULT:"):])


@pytest.fixture(scope="module")
def wheel_cache() -> Path:
    return bx.default_cache_dir()


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory, wheel_cache: Path) -> tuple[Path, str]:
    """(zip, stdout) of ``python -m model_export.packaging.build_extension --out DIR`` (downloads into
    the cache once)."""
    out = tmp_path_factory.mktemp("dist")
    run = _build(out, "--cache", str(wheel_cache))
    assert run.returncode == 0, run.stdout + run.stderr
    zips = list(out.glob("*.zip"))
    assert [z.name for z in zips] == [f"{EXT_ID}-0.1.0.zip"]
    return zips[0], run.stdout


def _blender_ext() -> types.ModuleType:
    """Blender's extension CLI module (pure Python), loaded from the installed bpy."""
    found = bx.blender_validator()
    if found is None:
        pytest.skip("bpy is not installed: Blender's extension tools are not available")
    spec = importlib.util.spec_from_file_location("_blender_ext_for_tests", found[0])
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _zip_manifest(zf: zipfile.ZipFile) -> dict:
    return tomllib.loads(zf.read("blender_manifest.toml").decode())


def _has_register(source: str) -> bool:
    names = set()
    for node in ast.parse(source).body:
        if isinstance(node, ast.FunctionDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            for t in node.targets:
                names.update(n.id for n in ast.walk(t) if isinstance(n, ast.Name))
    return {"register", "unregister"} <= names


# ---------------------------------------------------------------------------------------------------------
# The build and the zip


def test_cli_prints_the_zip_path_and_size(built: tuple[Path, str]) -> None:
    path, stdout = built
    m = re.search(r"^(\S+\.zip) (\d+) bytes", stdout, re.M)
    assert m, stdout
    assert Path(m.group(1)) == path and int(m.group(2)) == path.stat().st_size
    assert 1_000_000 < path.stat().st_size < 64 * 2**20


def test_zip_holds_the_package_at_its_root_and_nothing_else(built: tuple[Path, str]) -> None:
    path, _ = built
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        assert zf.testzip() is None
        weights = zf.read("weights/couch_models.npz")
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert not [n for n in names if "__pycache__" in n or n.endswith((".pyc", ".pyo")) or "/." in "/" + n]
    assert not [n for n in names if n.startswith(("tests/", "couch_addon/", "model_export/"))]
    assert len(names) == len(set(names))
    # Exactly the package's files (whatever modules it has now) plus the manifest and the wheels.
    expected = {p.relative_to(PKG).as_posix() for p in PKG.rglob("*")
                if p.is_file() and not {"__pycache__", "tests"} & set(p.parts) and p.suffix not in (".pyc", ".pyo")
                and not p.name.startswith(("test_", "."))}
    assert {"core/rollout.py", "core/nets.py", "blender/bake.py", "blender/rig.py"} <= expected
    assert {n for n in names if n != "blender_manifest.toml" and not n.startswith("wheels/")} == expected
    assert weights == (PKG / "weights" / "couch_models.npz").read_bytes()


def test_zip_code_imports_its_own_modules_relatively(built: tuple[Path, str]) -> None:
    """Installed as bl_ext.<repo>.couch_chair_interactions, the package must not import the repo's names."""
    path, _ = built
    absolute = []
    with zipfile.ZipFile(path) as zf:
        sources = {n: zf.read(n).decode() for n in zf.namelist() if n.endswith(".py")}
    assert "core/rollout.py" in sources
    for name, src in sources.items():
        for node in ast.walk(ast.parse(src, filename=name)):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                    [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            absolute += [f"{name}: {m}" for m in mods
                         if m.split(".")[0] in ("couch_addon", "model_export", "tests", "torch")]
    assert absolute == []


def test_zip_manifest_is_the_repo_manifest_plus_the_bundled_wheels(built: tuple[Path, str]) -> None:
    path, _ = built
    repo = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert "wheels" not in repo and "build" not in repo
    with zipfile.ZipFile(path) as zf:
        manifest = _zip_manifest(zf)
        in_zip = {n for n in zf.namelist() if n.startswith("wheels/")}
    wheels = manifest.pop("wheels")
    assert manifest == repo
    assert {w.removeprefix("./") for w in wheels} == in_zip
    names = [Path(w).name for w in wheels]
    assert not [n for n in names if n.lower().startswith("numpy")]
    assert {bx.parse_wheel_name(n)[:2] for n in names} == {("trimesh", "4.6.8"), ("xatlas", "0.0.11"),
                                                           ("threadpoolctl", "3.6.0")}
    # The pins are pyproject's.
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert {"trimesh==4.6.8", "xatlas==0.0.11", "threadpoolctl==3.6.0"} <= set(deps)


def test_every_platform_gets_one_loadable_wheel_of_each_package_by_blenders_rules(built: tuple[Path, str]) -> None:
    ext = _blender_ext()
    path, _ = built
    with zipfile.ZipFile(path) as zf:
        manifest = _zip_manifest(zf)
    assert ext.pkg_manifest_from_dict_and_validate(manifest, from_repo=False, strict=True).id == EXT_ID
    assert {"linux-x64", "windows-x64", "macos-arm64"} <= set(manifest["platforms"])
    for platform in manifest["platforms"]:
        # Blender's own filter: which of the listed wheels it installs on this platform, then per
        # Python (Blender installs those of its own Python): one of each package for every Python.
        chosen = ext.paths_filter_wheels_by_platform(manifest["wheels"], platform)
        for tag in ("cp311", "cp313"):
            fit = [w for w in chosen if bx.wheel_supports(Path(w).name, platform, tag)]
            packages = sorted(bx.parse_wheel_name(Path(w).name)[0] for w in fit)
            assert packages == ["threadpoolctl", "trimesh", "xatlas"], (platform, tag, chosen)
    # Wheels for the Pythons of every Blender the manifest admits (4.4-5.0: 3.11, 5.1: 3.13), no others.
    versions = ext.python_versions_from_wheels(manifest["wheels"])
    assert isinstance(versions, set) and {v for v in versions if len(v) == 2} == {(3, 11), (3, 13)}, versions
    admitted = {bx.BLENDER_PYTHON[v] for v in bx.check_blender_range(manifest)}
    assert admitted == {"3.11", "3.13"} == set(bx.PYTHON_VERSIONS)
    xatlas = sorted(Path(w).name for w in manifest["wheels"] if Path(w).name.startswith("xatlas"))
    assert len(xatlas) == 2 * len(manifest["platforms"]), xatlas      # one per platform and Python
    with zipfile.ZipFile(path) as zf:
        cp313 = sum(i.file_size for i in zf.infolist() if "-cp313-" in i.filename)
    print(f"zip {path.stat().st_size / 2**20:.1f} MiB, of which cp313 wheels {cp313 / 2**20:.2f} MiB")
    assert 0 < cp313 < 1.5 * 2**20 and path.stat().st_size < 20 * 2**20   # a second Python costs ~0.9 MB


@pytest.mark.parametrize("tag", ["any", "manylinux_2_17_x86_64", "manylinux2014_x86_64", "manylinux_2_28_aarch64",
                                 "musllinux_1_1_x86_64", "linux_x86_64", "win_amd64", "win_arm64",
                                 "macosx_11_0_arm64", "macosx_10_14_x86_64", "macosx_10_9_universal2"])
def test_wheel_platform_tags_map_like_blender(tag: str) -> None:
    ext = _blender_ext()
    assert bx.blender_platforms_of_tag(tag) == set(ext.blender_platforms_from_wheel_platform(tag) if tag != "any"
                                                  else ["any"])


def test_wheel_selection_is_strict_about_python_abi_and_platform() -> None:
    assert bx.wheel_supports("xatlas-0.0.11-cp311-cp311-win_amd64.whl", "windows-x64")
    assert not bx.wheel_supports("xatlas-0.0.11-cp311-cp311-win_amd64.whl", "linux-x64")
    assert not bx.wheel_supports("xatlas-0.0.11-cp312-cp312-win_amd64.whl", "windows-x64")
    assert bx.wheel_supports("trimesh-4.6.8-py3-none-any.whl", "macos-arm64")
    assert bx.wheel_supports("x-1.0-cp311-abi3-manylinux_2_17_x86_64.manylinux2014_x86_64.whl", "linux-x64")
    assert bx.wheel_supports("x-1.0-cp39-abi3-macosx_10_9_universal2.whl", "macos-x64")  # stable ABI, 3.9+
    assert not bx.wheel_supports("x-1.0-cp312-abi3-macosx_10_9_universal2.whl", "macos-x64")  # needs 3.12+
    assert not bx.wheel_supports("x-1.0-cp39-cp39-macosx_10_9_universal2.whl", "macos-x64")
    assert not bx.wheel_supports("x-1.0-py2-none-any.whl", "linux-x64")
    assert bx.wheel_supports("x-1.0-py2.py3-none-any.whl", "linux-x64")
    with pytest.raises(ValueError):
        bx.parse_wheel_name("trimesh-4.6.8.tar.gz")


def test_manifest_text_gets_the_wheels_before_its_first_table() -> None:
    text = (ROOT / "blender_manifest.toml").read_text()
    out = bx.manifest_with_wheels(text, ["./wheels/a-1-py3-none-any.whl", "./wheels/b-2-py3-none-any.whl"])
    data = tomllib.loads(out)
    assert data["wheels"] == ["./wheels/a-1-py3-none-any.whl", "./wheels/b-2-py3-none-any.whl"]
    assert data["permissions"] == tomllib.loads(text)["permissions"]
    assert out.startswith(text.split("[permissions]")[0])


def test_rebuild_is_offline_from_the_cache_or_wheels_dir_and_byte_identical(
        built: tuple[Path, str], wheel_cache: Path, tmp_path: Path) -> None:
    first, _ = built
    offline = _env() | {"PIP_NO_INDEX": "1", "PIP_INDEX_URL": "http://127.0.0.1:9/simple"}
    again = _build(tmp_path / "again", "--cache", str(wheel_cache), env=offline)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "downloading" not in again.stdout
    # Only the needed wheels, from a folder of exactly those: --wheels is fully offline.
    with zipfile.ZipFile(first) as zf:
        only = tmp_path / "only"
        only.mkdir()
        for n in zf.namelist():
            if n.startswith("wheels/"):
                (only / Path(n).name).write_bytes(zf.read(n))
    local = _build(tmp_path / "local", "--wheels", str(only), env=offline)
    assert local.returncode == 0, local.stdout + local.stderr
    for out in ("again", "local"):
        other = tmp_path / out / first.name
        if other.read_bytes() != first.read_bytes():
            with zipfile.ZipFile(first) as a, zipfile.ZipFile(other) as b:
                crc_a = {i.filename: i.CRC for i in a.infolist()}
                crc_b = {i.filename: i.CRC for i in b.infolist()}
            differ = sorted(n for n in crc_a.keys() | crc_b.keys() if crc_a.get(n) != crc_b.get(n))
            pytest.fail(f"{out} build differs from the first in {differ} (a package file edited meanwhile?)")


def test_missing_wheels_are_named_and_no_zip_is_left(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    run = _build(tmp_path / "out", "--wheels", str(tmp_path / "empty"))
    assert run.returncode == 1
    assert "xatlas==0.0.11 for linux-x64" in run.stderr and "trimesh==4.6.8 for windows-x64" in run.stderr
    assert not list(tmp_path.rglob("*.zip"))


def test_repo_manifest_has_no_generated_entries() -> None:
    data = bx.read_manifest()
    assert data["id"] == EXT_ID and data["id"].isidentifier()
    assert len(data["tagline"]) <= 64 and data["license"] == ["SPDX:GPL-3.0-or-later"]
    assert data["schema_version"] == "1.0.0"
    assert tuple(int(x) for x in data["blender_version_min"].split(".")) >= (4, 4, 0)


def test_manifest_admits_only_blenders_on_the_wheels_python(monkeypatch: pytest.MonkeyPatch) -> None:
    """blender_version_max stops below the first Blender on a Python no bundled wheel is for (5.1, on
    3.13, is admitted: cp313 wheels are bundled), and below releases whose Python is not known."""
    data = bx.read_manifest()
    assert bx.check_blender_range(data) == [(4, 4), (4, 5), (5, 0), (5, 1)]
    assert {bx.BLENDER_PYTHON[v] for v in bx.check_blender_range(data)} == set(bx.PYTHON_VERSIONS)
    base = {k: v for k, v in data.items() if k != "blender_version_max"}
    with pytest.raises(bx.BuildError, match=r"no blender_version_max.*set blender_version_max = \"5.2.0\""):
        bx.check_blender_range(base)
    with pytest.raises(bx.BuildError, match="not known here"):
        bx.check_blender_range({**base, "blender_version_max": "5.3.0"})
    with pytest.raises(bx.BuildError, match="is not above"):
        bx.check_blender_range({**base, "blender_version_max": "4.4.0"})
    assert bx.check_blender_range({**base, "blender_version_max": "5.0.1"}) == [(4, 4), (4, 5), (5, 0)]
    monkeypatch.setattr(bx, "PYTHON_VERSIONS", ("3.11",))      # cp311 wheels only: 5.1 must be excluded
    with pytest.raises(bx.BuildError, match=r"Blender 5.1 runs Python 3.13.*lower blender_version_max to 5.1.0"):
        bx.check_blender_range(data)
    with pytest.raises(bx.BuildError, match=r"no blender_version_max.*set blender_version_max = \"5.1.0\""):
        bx.check_blender_range(base)
    monkeypatch.setattr(bx, "BLENDER_PYTHON", {(4, 4): "3.11", (4, 5): "3.11"})   # releases not yet known
    with pytest.raises(bx.BuildError, match="not known here"):
        bx.check_blender_range({**base, "blender_version_max": "5.1.0"})


def test_wheel_selection_needs_a_wheel_for_every_python(tmp_path: Path) -> None:
    """select_wheels wants each (package, platform, Python): a cp311-only folder misses cp313."""
    for name in ("xatlas-0.0.11-cp311-cp311-win_amd64.whl", "trimesh-4.6.8-py3-none-any.whl"):
        (tmp_path / name).write_bytes(b"")
    assert [w.name for w in bx.select_wheels(tmp_path, ["xatlas==0.0.11", "trimesh==4.6.8"], ["windows-x64"],
                                             ["3.11"])] == ["trimesh-4.6.8-py3-none-any.whl",
                                                            "xatlas-0.0.11-cp311-cp311-win_amd64.whl"]
    with pytest.raises(bx.BuildError, match=r"xatlas==0.0.11 for windows-x64 \(Python 3.13\)") as e:
        bx.select_wheels(tmp_path, ["xatlas==0.0.11", "trimesh==4.6.8"], ["windows-x64"])
    assert "trimesh" not in str(e.value)          # the pure wheel serves both Pythons
    (tmp_path / "xatlas-0.0.11-cp313-cp313-win_amd64.whl").write_bytes(b"")
    assert len(bx.select_wheels(tmp_path, ["xatlas==0.0.11", "trimesh==4.6.8"], ["windows-x64"])) == 3


# ---------------------------------------------------------------------------------------------------------
# Blender's validator and a real install


@needs_bpy
def test_blenders_validator_accepts_the_manifest_and_the_zip(built: tuple[Path, str], tmp_path: Path) -> None:
    path, _ = built
    src = tmp_path / "src"
    src.mkdir()
    (src / "blender_manifest.toml").write_bytes((ROOT / "blender_manifest.toml").read_bytes())
    (src / "__init__.py").write_bytes((PKG / "__init__.py").read_bytes())
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "__init__.py").write_text("")
    (bad / "blender_manifest.toml").write_text(re.sub(
        r'(?m)^tagline = .*$', 'tagline = "' + "x" * 70 + '"', (ROOT / "blender_manifest.toml").read_text()))
    # What `blender --command extension validate PATH` runs, with Blender's tag list.
    res = _run_blender("""
        import json, sys
        import bpy  # noqa: F401  (puts Blender's scripts on sys.path)
        from bl_pkg import bl_extension_cli
        rcs = [bl_extension_cli.cli_extension_handler(["validate", p]) for p in sys.argv[1:]]
        print("RESULT:" + json.dumps(rcs))
    """, tmp_path, tmp_path / "user", str(src), str(path), str(bad))
    assert res == [0, 0, 1]


_SESSION_INSTALL = """
    import json, os, sys
    import bpy

    zip_path, name = sys.argv[1], sys.argv[2]
    prefs = bpy.context.preferences
    prefs.system.use_online_access = False
    couch_types = lambda: sorted(t for t in dir(bpy.types) if "couch" in t.lower())
    before = couch_types()
    ok = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    mod = sys.modules.get(name)
    repo = next(r for r in prefs.extensions.repos if r.module == "user_default")
    site = os.path.join(bpy.utils.user_resource("EXTENSIONS"), ".local", "lib", "python3.11", "site-packages")
    res = dict(
        ok=sorted(ok), enabled=name in prefs.addons, file=getattr(mod, "__file__", None),
        repo_dir=repo.directory, site=site, site_listing=sorted(os.listdir(site)) if os.path.isdir(site) else None,
        submodule_files=sorted(getattr(m, "__file__", None) or "" for k, m in sys.modules.items()
                               if k.startswith(name + ".")),
        couch_addon_imported=any(k == "couch_addon" or k.startswith("couch_addon.") for k in sys.modules),
        types_before=before, types_enabled=couch_types(), scene_couch=hasattr(bpy.types.Scene, "couch"),
        ops=sorted(dir(bpy.ops.couch)),
    )
    bpy.ops.wm.save_userpref()
    print("RESULT:" + json.dumps(res))
"""

_SESSION_RESTART = """
    import importlib, json, os, sys
    import bpy

    name, site = sys.argv[1], sys.argv[2]
    prefs = bpy.context.preferences
    bpy.ops.wm.read_userpref()  # a restart: the saved preferences enable the extension again
    enabled = name in prefs.addons
    import numpy as np
    import trimesh
    import xatlas

    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    grid = np.array([[x, y, 0.0] for y in range(3) for x in range(3)], dtype=np.float32)
    faces = np.array([[a, a + 1, a + 4] for a in (0, 1, 3, 4)] + [[a, a + 4, a + 3] for a in (0, 1, 3, 4)],
                     dtype=np.uint32)
    vmap, idx, uvs = xatlas.parametrize(grid, faces)
    pkg = sys.modules[name]
    nets = importlib.import_module(name + ".core.nets")
    importlib.import_module(name + ".blender.bake")
    models = nets.load_models(os.path.join(os.path.dirname(pkg.__file__), "weights", "couch_models.npz"))

    def handlers_of_addon():
        out = []
        for attr in dir(bpy.app.handlers):
            lst = getattr(bpy.app.handlers, attr)
            if isinstance(lst, list):
                out += [f"{attr}:{getattr(f, '__module__', '')}" for f in lst
                        if str(getattr(f, "__module__", "")).startswith(name)]
        return out

    def keymap_items():
        kc = bpy.context.window_manager.keyconfigs.addon
        return [] if kc is None else [i.idname for km in kc.keymaps for i in km.keymap_items
                                      if i.idname.startswith("couch.")]

    couch_types = lambda: sorted(t for t in dir(bpy.types) if "couch" in t.lower())
    props = lambda: sorted(f"{T.__name__}.{a}" for T in (bpy.types.Scene, bpy.types.Object, bpy.types.WindowManager,
                                                         bpy.types.Armature) for a in dir(T) if "couch" in a.lower())
    enabled_state = dict(types=couch_types(), props=props(), ops=sorted(dir(bpy.ops.couch)),
                         handlers=handlers_of_addon())
    bpy.ops.preferences.addon_disable(module=name)
    res = dict(
        enabled=enabled, trimesh=[trimesh.__file__, trimesh.__version__], xatlas=xatlas.__file__,
        box_volume=float(box.volume), uv_shape=list(uvs.shape), uv_range=[float(uvs.min()), float(uvs.max())],
        vmap_len=int(len(vmap)), models=type(models).__name__, pkg_file=pkg.__file__,
        submodule_files=sorted(getattr(m, "__file__", None) or "" for k, m in sys.modules.items()
                               if k.startswith(name + ".")),
        couch_addon_imported=any(k == "couch_addon" or k.startswith("couch_addon.") for k in sys.modules),
        enabled_state=enabled_state,
        disabled=dict(enabled=name in prefs.addons, types=couch_types(), props=props(),
                      ops=sorted(dir(bpy.ops.couch)), handlers=handlers_of_addon(), keymaps=keymap_items(),
                      site_listing=sorted(os.listdir(site)) if os.path.isdir(site) else []),
    )
    print("RESULT:" + json.dumps(res))
"""


@pytest.fixture(scope="module")
def installed(built: tuple[Path, str], tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Install the zip in a clean bpy (enable on install), then restart Blender and disable it.

    While ``couch_addon/__init__.py`` has no register()/unregister() (another engineer is writing them),
    Blender cannot enable the package at all; then the zip installed here gets a stand-in no-op
    register()/unregister() appended to its __init__.py, so the packaging (module location, wheels,
    weights) is still tested, and the operator test is skipped."""
    if not HAS_BPY:
        pytest.skip("the bpy module (Blender as a Python module) is not installed")
    path, _ = built
    tmp = tmp_path_factory.mktemp("install")
    with zipfile.ZipFile(path) as zf:
        init = zf.read("__init__.py").decode()
    real = _has_register(init)
    if not real:
        stand_in = tmp / path.name
        with zipfile.ZipFile(path) as src, zipfile.ZipFile(stand_in, "w", zipfile.ZIP_DEFLATED) as dst:
            for info in src.infolist():
                data = src.read(info)
                if info.filename == "__init__.py":
                    data += b"\n\n# Test stand-in (couch_addon/__init__.py has no register yet).\n" \
                            b"def register():\n    pass\n\n\ndef unregister():\n    pass\n"
                dst.writestr(info, data)
        path = stand_in
    user = tmp / "blender_user"
    first = _run_blender(_SESSION_INSTALL, tmp, user, str(path), MODULE)
    second = _run_blender(_SESSION_RESTART, tmp, user, MODULE, first["site"])
    return dict(real_register=real, user=str(user), install=first, restart=second)


def test_install_from_zip_enables_the_extension_from_its_installed_location(installed: dict) -> None:
    first, user = installed["install"], Path(installed["user"])
    assert first["ok"] == ["FINISHED"] and first["enabled"]
    pkg_dir = Path(first["repo_dir"]) / EXT_ID
    assert Path(first["file"]) == pkg_dir / "__init__.py"
    assert user in pkg_dir.parents and ROOT not in Path(first["file"]).parents
    assert all(ROOT not in Path(f).parents and pkg_dir in Path(f).parents for f in first["submodule_files"])
    # Relative imports only: the repository's couch_addon (importable here, it is pip-installed) stays unused.
    assert not first["couch_addon_imported"]
    weights = "weights/couch_models.npz"
    assert (pkg_dir / weights).read_bytes() == (PKG / weights).read_bytes()
    assert first["types_before"] == []


def test_bundled_wheels_install_and_import_in_blender(installed: dict) -> None:
    first, second = installed["install"], installed["restart"]
    site = Path(first["site"])
    listing = set(first["site_listing"] or [])
    assert {"trimesh", "trimesh-4.6.8.dist-info", "xatlas-0.0.11.dist-info"} <= listing, listing
    assert [n for n in listing if n.startswith("xatlas.cpython-311-x86_64-linux")], listing  # this platform's only
    assert not [n for n in listing if n.endswith(".pyd") or "darwin" in n]
    # After a restart Blender puts the extensions' site-packages first: the bundled copies are the ones used.
    assert second["enabled"]
    assert Path(second["trimesh"][0]).parent.parent == site and second["trimesh"][1] == "4.6.8"
    assert Path(second["xatlas"]).parent == site
    assert second["box_volume"] == pytest.approx(6.0)
    assert second["uv_shape"] == [second["vmap_len"], 2] and second["vmap_len"] >= 9
    assert 0.0 <= second["uv_range"][0] and second["uv_range"][1] <= 1.0
    # The shipped weights load from inside the installed package.
    pkg_dir = Path(first["file"]).parent
    assert second["models"] == "Models" and Path(second["pkg_file"]).parent == pkg_dir
    loaded = {Path(f).relative_to(pkg_dir).as_posix() for f in second["submodule_files"]}
    assert {"core/nets.py", "blender/bake.py"} <= loaded, loaded
    assert not second["couch_addon_imported"]


def test_disabling_leaves_nothing_behind(installed: dict) -> None:
    gone = installed["restart"]["disabled"]
    assert not gone["enabled"]
    left = {k: gone[k] for k in ("types", "props", "ops", "handlers", "keymaps")}
    assert left == {k: [] for k in left}, left
    # Blender removes the wheels of an extension that is no longer enabled.
    assert not [n for n in gone["site_listing"] if n.startswith(("trimesh", "xatlas"))], gone["site_listing"]


def test_operators_and_settings_come_and_go_with_the_extension(installed: dict) -> None:
    if not installed["real_register"]:
        pytest.skip("couch_addon/__init__.py has no register()/unregister() yet: operator checks wait for it")
    first, on = installed["install"], installed["restart"]["enabled_state"]
    for state in (first["ops"], on["ops"]):
        assert {"create_body", "snap_contacts", "sample_contacts", "heatmap", "bake", "render_preview"} <= set(state)
    assert first["scene_couch"] and "Scene.couch" in on["props"]
    assert first["types_enabled"] and on["types"]
