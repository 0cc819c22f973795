"""Build the DDMR plant FMU from the project's own C sources (plant_fmu/c/).

One model (config.h, model.c) and generic FMI glue (fmi2Functions.c,
fmi3Functions.c, cosimulation.c) give two FMUs: FMI 2.0 and FMI 3.0, each with
both Model Exchange and Co-Simulation. The modelDescription.xml is written
from plant_fmu/variables.py; the FMI headers ship in plant_fmu/c/include/ so
that an FMU is self-contained.

The binary is compiled by calling the C compiler directly
(``cc -shared -fPIC -O2 ... -lm``) through ddmr_build, the project's one
compile-and-cache builder ($CC, else cc, else gcc). The source FMUs also
carry what ``fmpy compile`` needs (FMI 2: <SourceFiles>; FMI 3:
sources/buildDescription.xml); note that fmpy's generated CMake project does
not link libm, so build that way with
``fmpy.build.build_platform_binary(unzipdir, cmake_options={"CMAKE_C_STANDARD_LIBRARIES:STRING": "-lm"})``
(the ``fmpy compile`` command line cannot pass it; CMAKE_SHARED_LINKER_FLAGS
does not work either: it lands before the objects).

Builds are cached under ``$DDMR_HIL_CACHE/fmu/<key>/`` (default
``~/.cache/ddmr-hil/fmu/<key>/``), where the key (:func:`cache_key`) covers the
sources, this file, the variable table, the flags and the compiler's identity
and version, so any change rebuilds. Concurrent builders each build in a
temporary directory and rename it into place; the first rename wins and the
others discard theirs. Old builds are cleaned by ddmr_build's policy.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
import time
import uuid
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import ddmr_build
from ddmr_build import default_cache_root

from . import variables as _variables
from .variables import UNITS, VARIABLES, Variable

SOURCE_DIR = Path(__file__).resolve().parent / "c"
MODEL_SOURCES = ("model.c", "cosimulation.c")
GLUE_SOURCES = {2: "fmi2Functions.c", 3: "fmi3Functions.c"}
CFLAGS = ("-shared", "-fPIC", "-O2", "-std=c99", "-Wall", "-fvisibility=hidden")
LIBS = ("-lm",)  # explicit: without it the .so loads only into a process that already has libm
FMU_NAME = "ddmr_plant.fmu"
_ZIP_DATE = (2024, 1, 1, 0, 0, 0)  # fixed, so the same sources give the same FMU bytes


class FMUBuildError(ddmr_build.BuildError):
    """The C sources could not be turned into an FMU (compiler error, bad config.h): a bug, with its traceback."""


class CompilerNotFoundError(ddmr_build.CompilerNotFoundError, FMUBuildError):
    """There is no C compiler to build the FMU with (``cc``, or $CC): the user's machine to fix, exit 2."""


# --------------------------------------------------------------------------
# public API


def source_fmu(fmi_version: int = 2, *, source_dir: Path | None = None,
               cache_root: Path | None = None) -> Path:
    """A source-only FMU (no binary) for ``fmi_version`` 2 or 3, in the cache."""
    return _ensure_built(fmi_version, compiled=False, source_dir=source_dir,
                         cache_root=cache_root) / FMU_NAME


def compiled_fmu(fmi_version: int = 2, *, source_dir: Path | None = None,
                 cache_root: Path | None = None) -> Path:
    """The FMU with binary and sources, compiled on first use into the cache."""
    return _ensure_built(fmi_version, compiled=True, source_dir=source_dir,
                         cache_root=cache_root) / FMU_NAME


def compiled_fmu_dir(fmi_version: int = 2, *, source_dir: Path | None = None,
                     cache_root: Path | None = None) -> Path:
    """The unpacked tree of compiled_fmu(), ready to load without extracting."""
    return _ensure_built(fmi_version, compiled=True, source_dir=source_dir,
                         cache_root=cache_root) / "unpacked"


def build_fmu(out: Path, fmi_version: int = 2) -> Path:
    """Writes a self-contained FMU (binary for this platform + sources) to ``out``."""
    out = Path(out)
    src = compiled_fmu(fmi_version)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, out)
    return out


def fmu_sha256(path: Path | str) -> str:
    """Hex SHA-256 of a file (an FMU), to record which FMU a run used."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 16), b""):
            h.update(chunk)
    return h.hexdigest()


def sources_sha256(source_dir: Path | None = None) -> str:
    """SHA-256 over everything a build depends on: C sources, variable table, this file, flags."""
    source_dir = Path(source_dir or SOURCE_DIR)
    h = hashlib.sha256()
    for f in _source_files(source_dir):
        h.update(f.relative_to(source_dir).as_posix().encode() + b"\0")
        h.update(f.read_bytes() + b"\0")
    for extra in (Path(__file__), Path(_variables.__file__)):
        h.update(extra.read_bytes() + b"\0")
    h.update(" ".join(CFLAGS + LIBS).encode())
    return h.hexdigest()


# --------------------------------------------------------------------------
# config.h


def read_config(source_dir: Path | None = None) -> dict:
    """Model identifier, number of states and value references from config.h."""
    text = (Path(source_dir or SOURCE_DIR) / "config.h").read_text()
    ident = re.search(r"#define\s+MODEL_IDENTIFIER\s+(\w+)", text)
    nx = re.search(r"#define\s+NX\s+(\d+)", text)
    if not (ident and nx):
        raise FMUBuildError("config.h must define MODEL_IDENTIFIER and NX")
    vrs = {m.group(1): int(m.group(2)) for m in re.finditer(r"\bvr_(\w+)\s*=\s*(\d+)", text)}
    return {"model_identifier": ident.group(1), "nx": int(nx.group(1)),
            "value_references": vrs}


def _c_name(v: Variable) -> str:
    return f"der_{v.derivative_of}" if v.derivative_of else v.name


def check_value_references(source_dir: Path | None = None) -> dict:
    """Fails unless config.h and variables.py give every variable the same value reference."""
    config = read_config(source_dir)
    c_vrs = dict(config["value_references"])
    c_vrs.pop("time", None)
    py_vrs = {_c_name(v): v.vr for v in VARIABLES}
    if c_vrs != py_vrs:
        diff = sorted(set(c_vrs.items()) ^ set(py_vrs.items()))
        raise FMUBuildError(f"value references of config.h and variables.py differ: {diff}")
    n_states = sum(1 for v in VARIABLES if v.derivative_of)
    if n_states != config["nx"]:
        raise FMUBuildError(f"config.h NX = {config['nx']} but variables.py has {n_states} states")
    return config


# --------------------------------------------------------------------------
# model description


def _fmt(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(float(value))


def _unit_definitions(parent: ET.Element, fmi_version: int) -> None:
    units = ET.SubElement(parent, "UnitDefinitions")
    used = sorted({v.unit for v in VARIABLES if v.unit})
    for name in used:
        unit = ET.SubElement(units, "Unit", name=name)
        ET.SubElement(unit, "BaseUnit", {k: str(e) for k, e in UNITS[name].items()})


def _log_categories(parent: ET.Element) -> None:
    cats = ET.SubElement(parent, "LogCategories")
    ET.SubElement(cats, "Category", name="logEvents", description="debug messages")
    ET.SubElement(cats, "Category", name="logStatusError", description="errors")


def _source_file_names(fmi_version: int) -> list[str]:
    return [*MODEL_SOURCES, GLUE_SOURCES[fmi_version]]


TOKEN_HEADER = "instantiationToken.h"  # generated into sources/ by the build; config.h includes it
_TOKEN_PLACEHOLDER = "{00000000-0000-0000-0000-000000000000}"


def instantiation_token(description_without_token: str) -> str:
    """The FMI 2 guid / FMI 3 instantiationToken of a model description: a UUID-shaped
    SHA-256 of its text with the token left as the all-zero placeholder, so any change of
    the interface (variables, value references, structure, FMI version) changes it."""
    digest = hashlib.sha256(description_without_token.encode()).hexdigest()
    return "{" + str(uuid.UUID(digest[:32])) + "}"


def model_description(fmi_version: int, *, source_dir: Path | None = None) -> str:
    """The modelDescription.xml text for FMI ``fmi_version`` (2 or 3); its guid or
    instantiationToken is instantiation_token() of the same text with the placeholder."""
    text = _model_description(fmi_version, _TOKEN_PLACEHOLDER, source_dir)
    return _model_description(fmi_version, instantiation_token(text), source_dir)


def token_header(token: str) -> str:
    """The generated C header that gives the binary the token of its model description."""
    return ("/* Generated by plant_fmu/build.py: the SHA-256 of this FMU's modelDescription.xml\n"
            " * (with the token itself left as the placeholder). Do not edit. */\n"
            f'#define INSTANTIATION_TOKEN "{token}"\n')


def _dependencies(v: Variable, key) -> dict:
    if v.depends_on is None:
        return {}
    return {"dependencies": " ".join(str(k) for k in sorted(key(n) for n in v.depends_on))}


def _model_description(fmi_version: int, token: str, source_dir: Path | None) -> str:
    config = check_value_references(source_dir)
    ident = config["model_identifier"]
    description = ("Differential-drive mobile robot plant: kinematics of the point a0 ahead "
                   "of the axle and (v, w) dynamics of the seed paper, section 2")
    tool = "ddmr-hil plant_fmu/build.py"
    experiment = {"startTime": "0.0", "stopTime": "10.0", "stepSize": "0.001"}
    if fmi_version == 2:
        root = ET.Element("fmiModelDescription", fmiVersion="2.0", modelName=ident, guid=token,
                          description=description, generationTool=tool,
                          variableNamingConvention="structured", numberOfEventIndicators="0")
        flags = {"canGetAndSetFMUstate": "true", "canSerializeFMUstate": "true",
                 "canNotUseMemoryManagementFunctions": "true"}
        me = ET.SubElement(root, "ModelExchange", modelIdentifier=ident,
                           completedIntegratorStepNotNeeded="true", **flags)
        cs = ET.SubElement(root, "CoSimulation", modelIdentifier=ident,
                           canHandleVariableCommunicationStepSize="true", **flags)
        for interface in (me, cs):
            files = ET.SubElement(interface, "SourceFiles")
            for name in _source_file_names(2):
                ET.SubElement(files, "File", name=name)
        _unit_definitions(root, 2)
        _log_categories(root)
        ET.SubElement(root, "DefaultExperiment", tolerance="1e-06", **experiment)
        mv = ET.SubElement(root, "ModelVariables")
        index = {v.name: i + 1 for i, v in enumerate(VARIABLES)}
        for v in VARIABLES:
            attrs = {"name": v.name, "valueReference": str(v.vr), "description": v.description,
                     "causality": v.causality, "variability": v.variability}
            if v.initial:
                attrs["initial"] = v.initial
            sv = ET.SubElement(mv, "ScalarVariable", attrs)
            type_attrs = {}
            if v.unit:
                type_attrs["unit"] = v.unit
            if v.derivative_of:
                type_attrs["derivative"] = str(index[v.derivative_of])
            if v.start is not None:
                type_attrs["start"] = _fmt(v.start)
            ET.SubElement(sv, "Real" if v.type == "Float64" else "Boolean", type_attrs)
        ms = ET.SubElement(root, "ModelStructure")
        outputs = ET.SubElement(ms, "Outputs")
        for v in VARIABLES:
            if v.causality == "output":
                ET.SubElement(outputs, "Unknown", index=str(index[v.name]),
                              **_dependencies(v, index.__getitem__))
        ders = ET.SubElement(ms, "Derivatives")
        for v in VARIABLES:
            if v.derivative_of:
                ET.SubElement(ders, "Unknown", index=str(index[v.name]))
        inits = ET.SubElement(ms, "InitialUnknowns")
        for v in _initial_unknowns():
            ET.SubElement(inits, "Unknown", index=str(index[v.name]))
    elif fmi_version == 3:
        root = ET.Element("fmiModelDescription", fmiVersion="3.0", modelName=ident,
                          instantiationToken=token, description=description,
                          generationTool=tool, variableNamingConvention="structured")
        flags = {"canGetAndSetFMUState": "true", "canSerializeFMUState": "true"}
        ET.SubElement(root, "ModelExchange", modelIdentifier=ident,
                      needsCompletedIntegratorStep="false", **flags)
        ET.SubElement(root, "CoSimulation", modelIdentifier=ident,
                      canHandleVariableCommunicationStepSize="true", **flags)
        _unit_definitions(root, 3)
        _log_categories(root)
        ET.SubElement(root, "DefaultExperiment", tolerance="1e-06", **experiment)
        mv = ET.SubElement(root, "ModelVariables")
        ET.SubElement(mv, "Float64", name="time", valueReference="0", causality="independent",
                      variability="continuous", description="simulation time", unit="s")
        by_name = {v.name: v for v in VARIABLES}
        for v in VARIABLES:
            attrs = {"name": v.name, "valueReference": str(v.vr), "description": v.description,
                     "causality": v.causality, "variability": v.variability}
            if v.initial:
                attrs["initial"] = v.initial
            if v.unit:
                attrs["unit"] = v.unit
            if v.derivative_of:
                attrs["derivative"] = str(by_name[v.derivative_of].vr)
            if v.start is not None:
                attrs["start"] = _fmt(v.start)
            ET.SubElement(mv, v.type, attrs)
        ms = ET.SubElement(root, "ModelStructure")
        for v in VARIABLES:
            if v.causality == "output":
                ET.SubElement(ms, "Output", valueReference=str(v.vr),
                              **_dependencies(v, lambda n: by_name[n].vr))
        for v in VARIABLES:
            if v.derivative_of:
                ET.SubElement(ms, "ContinuousStateDerivative", valueReference=str(v.vr))
        for v in _initial_unknowns():
            ET.SubElement(ms, "InitialUnknown", valueReference=str(v.vr))
    else:
        raise ValueError(f"fmi_version = {fmi_version!r}: must be 2 or 3")
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _initial_unknowns() -> list[Variable]:
    """Outputs, states and derivatives whose initial value the FMU calculates."""
    by_name = {v.name: v for v in VARIABLES}
    chosen = {v.name for v in VARIABLES if v.causality == "output" and v.initial != "exact"}
    for v in VARIABLES:
        if v.derivative_of:
            for name in (v.name, v.derivative_of):
                if by_name[name].initial in ("approx", "calculated"):
                    chosen.add(name)
    return [v for v in VARIABLES if v.name in chosen]


def build_description(fmi_version: int = 3) -> str:
    """sources/buildDescription.xml of the FMI 3 source FMU."""
    config = read_config()
    root = ET.Element("fmiBuildDescription", fmiVersion="3.0")
    bc = ET.SubElement(root, "BuildConfiguration", modelIdentifier=config["model_identifier"])
    fs = ET.SubElement(bc, "SourceFileSet", language="C99")
    for name in _source_file_names(fmi_version):
        ET.SubElement(fs, "SourceFile", name=name)
    ET.SubElement(bc, "Library", name="m", description="libm (sin, cos, tanh, ceil)")
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


# --------------------------------------------------------------------------
# building


def _source_files(source_dir: Path) -> list[Path]:
    return sorted(p for p in source_dir.rglob("*") if p.is_file() and p.suffix in (".c", ".h"))


def _binary_dir(fmi_version: int) -> str:
    import fmpy  # the platform names fmpy looks for

    return fmpy.platform if fmi_version == 2 else fmpy.platform_tuple


def _write_tree(tree: Path, fmi_version: int, source_dir: Path) -> None:
    """modelDescription.xml and sources/ (flat: every .c and .h, FMI headers included)."""
    (tree / "sources").mkdir(parents=True)
    description = model_description(fmi_version, source_dir=source_dir)
    (tree / "modelDescription.xml").write_text(description)
    token = ET.fromstring(description).get("guid" if fmi_version == 2 else "instantiationToken")
    (tree / "sources" / TOKEN_HEADER).write_text(token_header(token))
    glue_other = {GLUE_SOURCES[v] for v in GLUE_SOURCES if v != fmi_version}
    for f in _source_files(source_dir):
        if f.name in glue_other:
            continue
        shutil.copyfile(f, tree / "sources" / f.name)
    if fmi_version == 3:
        (tree / "sources" / "buildDescription.xml").write_text(build_description(3))


def _compile(tree: Path, fmi_version: int, model_identifier: str) -> Path:
    import fmpy

    sources = tree / "sources"
    out_dir = tree / "binaries" / _binary_dir(fmi_version)
    out_dir.mkdir(parents=True)
    binary = out_dir / (model_identifier + fmpy.sharedLibraryExtension)
    ddmr_build.run_compiler([*CFLAGS, "-I", str(sources), *[str(sources / f) for f in _source_file_names(fmi_version)],
                             "-o", str(binary), *LIBS], what=f"compiling the FMI {fmi_version} binary",
                            failed=FMUBuildError, not_found=CompilerNotFoundError)
    return binary


def cache_key(source_dir: Path | None = None) -> str:
    """The build's folder name in the cache: the sources' SHA-256 and the compiler's identity."""
    return ddmr_build.build_key(sources_sha256(source_dir))


def _zip_tree(tree: Path, fmu: Path) -> None:
    with zipfile.ZipFile(fmu, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(p for p in tree.rglob("*") if p.is_file()):
            info = zipfile.ZipInfo(f.relative_to(tree).as_posix(), date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, f.read_bytes())


def _ensure_built(fmi_version: int, *, compiled: bool, source_dir: Path | None,
                  cache_root: Path | None) -> Path:
    if fmi_version not in GLUE_SOURCES:
        raise ValueError(f"fmi_version = {fmi_version!r}: must be 2 or 3")
    source_dir = Path(source_dir or SOURCE_DIR)
    kind = f"fmi{fmi_version}" if compiled else f"fmi{fmi_version}-source"

    def build_into(work: Path) -> None:
        unpacked = work / "unpacked"
        _write_tree(unpacked, fmi_version, source_dir)
        if compiled:
            _compile(unpacked, fmi_version, read_config(source_dir)["model_identifier"])
        _zip_tree(unpacked, work / FMU_NAME)
        if not compiled:
            shutil.rmtree(unpacked)

    return ddmr_build.cached_build("fmu", cache_key(source_dir), build_into, sub=kind, cache_root=cache_root,
                                   ready=lambda f: (f / FMU_NAME).is_file(), failed=FMUBuildError)


def compile_seconds(fmi_version: int = 2) -> float:
    """Wall time of one uncached build (sources, compile, zip) in a throw-away cache."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        compiled_fmu(fmi_version, cache_root=Path(tmp))
        return time.perf_counter() - t0
