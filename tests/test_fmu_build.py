"""plant_fmu.build: the FMU files, the cache, rebuilds and concurrent builders."""
from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from plant_fmu import Plant, build


def _copy_sources(tmp_path: Path) -> Path:
    src = tmp_path / "c"
    shutil.copytree(build.SOURCE_DIR, src)
    return src


def test_compiled_fmu_is_cached_and_reused(tmp_path, monkeypatch):
    first = build.compiled_fmu(2, cache_root=tmp_path)
    mtime = first.stat().st_mtime_ns

    def no_compile(*args, **kwargs):
        raise AssertionError("the cached FMU should have been reused")

    monkeypatch.setattr(build, "_compile", no_compile)
    again = build.compiled_fmu(2, cache_root=tmp_path)
    assert again == first and again.stat().st_mtime_ns == mtime
    assert first.parent.parent.name == build.cache_key()
    assert first.parent.parent.parent == tmp_path / "fmu"


def test_cache_root_comes_from_ddmr_hil_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DDMR_HIL_CACHE", str(tmp_path))
    assert build.default_cache_root() == tmp_path
    fmu = build.source_fmu(2)
    assert fmu.is_relative_to(tmp_path / "fmu")
    monkeypatch.delenv("DDMR_HIL_CACHE")
    assert build.default_cache_root() == Path.home() / ".cache" / "ddmr-hil"


def test_changing_a_source_rebuilds(tmp_path):
    src = _copy_sources(tmp_path)
    cache = tmp_path / "cache"
    before = build.compiled_fmu(2, source_dir=src, cache_root=cache)
    model_c = src / "model.c"
    # a real change: the default c_r becomes 2.0
    text = model_c.read_text()
    assert "M->c_r = 1.0;" in text
    model_c.write_text(text.replace("M->c_r = 1.0;", "M->c_r = 2.0;"))
    after = build.compiled_fmu(2, source_dir=src, cache_root=cache)
    assert after != before and after.is_file() and before.is_file()
    assert build.fmu_sha256(after) != build.fmu_sha256(before)
    with zipfile.ZipFile(after) as zf:
        assert b"M->c_r = 2.0;" in zf.read("sources/model.c")


def test_config_and_variable_table_must_agree(tmp_path):
    src = _copy_sources(tmp_path)
    config = src / "config.h"
    config.write_text(config.read_text().replace("vr_h_max = 40", "vr_h_max = 140"))
    with pytest.raises(build.FMUBuildError, match="h_max"):
        build.compiled_fmu(2, source_dir=src, cache_root=tmp_path / "cache")


def test_compiler_errors_are_reported(tmp_path):
    src = _copy_sources(tmp_path)
    (src / "model.c").write_text((src / "model.c").read_text() + "\nthis is not C;\n")
    with pytest.raises(build.FMUBuildError, match="compiling the FMI 2 binary failed"):
        build.compiled_fmu(2, source_dir=src, cache_root=tmp_path / "cache")
    # nothing half-built is left where the next call would take it for a finished build
    assert not list((tmp_path / "cache" / "fmu").glob("*/fmi2/ddmr_plant.fmu"))


_CONCURRENT = """
import sys
from pathlib import Path
from plant_fmu import Plant, build
print(build.compiled_fmu(int(sys.argv[1]), cache_root=Path(sys.argv[2])))
"""


def test_two_processes_building_at_once_both_get_a_valid_fmu(tmp_path):
    procs = [subprocess.Popen([sys.executable, "-c", _CONCURRENT, "3", str(tmp_path)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], results
    paths = {out.strip() for out, _ in results}
    assert len(paths) == 1
    fmu = Path(paths.pop())
    assert validate_fmu(str(fmu)) == []
    # no temporary build directories left behind
    assert [p.name for p in fmu.parent.parent.iterdir() if p.name != ".last-used"] == ["fmi3"]


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_source_fmu_carries_sources_and_no_binary(fmi_version):
    fmu = build.source_fmu(fmi_version)
    with zipfile.ZipFile(fmu) as zf:
        names = set(zf.namelist())
    glue = f"fmi{fmi_version}Functions.c"
    other = f"fmi{5 - fmi_version}Functions.c"
    assert {"modelDescription.xml", "sources/model.c", "sources/cosimulation.c",
            f"sources/{glue}", "sources/config.h", "sources/model.h",
            f"sources/fmi{fmi_version}Functions.h"} <= names
    assert f"sources/{other}" not in names
    assert not any(n.startswith("binaries/") for n in names)
    md = read_model_description(str(fmu))
    files = md.buildConfigurations[0].sourceFileSets[0].sourceFiles
    assert sorted(files) == sorted(["model.c", "cosimulation.c", glue])
    if fmi_version == 3:
        assert "sources/buildDescription.xml" in names


def test_source_fmu_bytes_are_reproducible(tmp_path):
    a = build.source_fmu(2, cache_root=tmp_path / "a")
    b = build.source_fmu(2, cache_root=tmp_path / "b")
    assert build.fmu_sha256(a) == build.fmu_sha256(b)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_build_fmu_writes_a_self_contained_copy(tmp_path, fmi_version):
    out = build.build_fmu(tmp_path / "out" / "plant.fmu", fmi_version=fmi_version)
    assert out == tmp_path / "out" / "plant.fmu"
    assert build.fmu_sha256(out) == build.fmu_sha256(build.compiled_fmu(fmi_version))
    with zipfile.ZipFile(out) as zf:
        names = zf.namelist()
    platform_dir = build._binary_dir(fmi_version)
    assert f"binaries/{platform_dir}/ddmr_plant.so" in names or any(
        n.startswith(f"binaries/{platform_dir}/ddmr_plant.") for n in names)
    assert "sources/fmi2Functions.h" in names or "sources/fmi3Functions.h" in names
    assert validate_fmu(str(out)) == []


@pytest.mark.skipif(not sys.platform.startswith("linux") or shutil.which("ldd") is None,
                    reason="checks the ELF binary's libraries with ldd (Linux)")
def test_binary_links_libm_explicitly():
    so = next((build.compiled_fmu_dir(2) / "binaries").glob("*/ddmr_plant.so"))
    assert "libm.so" in subprocess.run(["ldd", str(so)], capture_output=True, text=True).stdout


@pytest.mark.skipif(shutil.which("cmake") is None, reason="fmpy's build path needs cmake")
@pytest.mark.parametrize("fmi_version", [2, 3])
def test_source_fmu_builds_with_fmpys_cmake_path_too(tmp_path, fmi_version):
    """Any FMI tool can rebuild the source FMU; here fmpy's own build (cmake + cc),
    in a subprocess because it prints cmake's output."""
    from fmpy import extract
    from fmpy.simulation import simulate_fmu

    unzipdir = tmp_path / "unzipped"
    extract(str(build.source_fmu(fmi_version)), str(unzipdir))
    build_dir = tmp_path / "cmake"
    build_dir.mkdir()
    result = subprocess.run(
        [sys.executable, "-c",
         "import sys; from fmpy.build import build_platform_binary as b; "
         "b(sys.argv[1], build_dir=sys.argv[2], "
         "cmake_options={'CMAKE_C_STANDARD_LIBRARIES:STRING': '-lm'})",
         str(unzipdir), str(build_dir)],
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    r = simulate_fmu(str(unzipdir), stop_time=1.0, output_interval=1.0,
                     start_values={"tau_L": 1.0, "tau_R": 1.0}, output=["v"])
    with Plant(fmi_version=fmi_version) as plant:
        expected = plant.step(1.0, 1.0, 1.0).v
    assert r["v"][-1] == pytest.approx(expected, rel=1e-9)
