"""The shape of the code: which package may import which (walked with ``ast``, function-local imports included), no
import cycle among the service's modules, and every extraction option defined once in the contract and derived by
the library, the service and the client."""

from __future__ import annotations

import ast
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from glfeat_contract.options import ExtractOptions, MatchOptions, specs

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {
    "glfeat": REPO / "glfeat",
    "glfeat_contract": REPO / "contract" / "glfeat_contract",
    "glfeat_service": REPO / "service" / "glfeat_service",
    "glfeat_client": REPO / "clients" / "glfeat_client",
}


def module_name(package: str, path: Path) -> str:
    parts = [package, *path.relative_to(PACKAGES[package]).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(package: str, path: Path) -> set[str]:
    """Absolute names of every module ``path`` imports, wherever the import statement is."""
    here = module_name(package, path)
    is_package = path.name == "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                prefix = ".".join([*base, node.module] if node.module else base)
            else:
                prefix = node.module
            out.add(prefix)
            out.update(f"{prefix}.{alias.name}" for alias in node.names)  # `from . import wire` names a module
    return out


def package_imports(package: str) -> dict[str, set[str]]:
    return {module_name(package, p): imports(package, p) for p in sorted(PACKAGES[package].rglob("*.py"))}


def top_levels(package: str) -> dict[str, set[str]]:
    return {mod: {name.split(".")[0] for name in names} for mod, names in package_imports(package).items()}


def offenders(package: str, forbidden: set[str]) -> dict[str, set[str]]:
    return {mod: tops & forbidden for mod, tops in top_levels(package).items() if tops & forbidden}


def test_the_import_walker_sees_local_and_relative_imports(tmp_path):
    """The walker itself: a function-local import and a relative import are both found (so the rules below can
    fail)."""
    pkg = PACKAGES["glfeat_service"]
    found = package_imports("glfeat_service")
    assert "glfeat_service.runtime" in found["glfeat_service.app"]
    assert "glfeat_service.routers.extract" in found["glfeat_service.app"]
    assert any(name.startswith("uvicorn") for name in found["glfeat_service.cli"])  # imported inside serve()
    assert (pkg / "cli.py").is_file()


def test_library_imports_neither_service_nor_client():
    assert offenders("glfeat", {"glfeat_service", "glfeat_client", "fastapi", "uvicorn", "httpx"}) == {}


def test_client_imports_neither_torch_nor_library_nor_service():
    assert offenders("glfeat_client", {"torch", "glfeat", "glfeat_service"}) == {}


def test_contract_imports_only_numpy_msgpack_and_the_standard_library():
    tops = set().union(*top_levels("glfeat_contract").values())
    third_party = {t for t in tops if t not in sys.stdlib_module_names and t != "glfeat_contract"}
    assert third_party <= {"numpy", "msgpack"}


def test_import_and_key_commands_do_not_load_torch(tmp_path):
    """``import glfeat``, ``glfeat keys`` and ``glfeat --help`` start in a fraction of a second: torch (seconds to
    import) is loaded only by what runs the network, and the library's public names still resolve."""
    keys_file = tmp_path / "api-keys"
    code = (
        "import sys, glfeat, glfeat_service\n"
        "from glfeat.cli import main\n"
        f"assert main(['keys', 'add', 'alice', '--file', {str(keys_file)!r}]) == 0\n"
        f"assert main(['keys', 'list', '--file', {str(keys_file)!r}]) == 0\n"
        "for argv in (['--help'], ['extract', '--help'], ['export', 'onnx', '--help']):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit as exit:\n"
        "        assert exit.code == 0, argv\n"
        "assert 'torch' not in sys.modules and 'fastapi' not in sys.modules, sorted(sys.modules)\n"
        "assert glfeat.GLFeat.__name__ == 'GLFeat' and glfeat.match.mutual_nn_match and 'torch' in sys.modules\n"
        "assert glfeat_service.Settings().port > 0\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "alice" in result.stdout.splitlines() and "--opset" in result.stdout
    assert keys_file.read_text().startswith("alice ")
    with pytest.raises(AttributeError, match="Nope"):
        import glfeat

        glfeat.Nope  # noqa: B018


def test_no_import_cycle_among_the_service_modules():
    found = package_imports("glfeat_service")
    graph = {mod: {name for name in names if name in found} for mod, names in found.items()}
    for mod in graph:  # a package's __init__ importing its own submodules is not a cycle
        graph[mod] = {m for m in graph[mod] if m != mod and not mod.startswith(m + ".")}
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(mod: str, path: list[str]) -> bool:
        state[mod] = 1
        for dep in sorted(graph[mod]):
            if state.get(dep) == 1:
                cycle.extend([*path[path.index(dep) :], dep] if dep in path else [mod, dep])
                return True
            if dep not in state and visit(dep, [*path, dep]):
                return True
        state[mod] = 2
        return False

    for mod in sorted(graph):
        if mod not in state and visit(mod, [mod]):
            break
    assert cycle == [], " -> ".join(cycle)


# ------------------------------------------------------------------------------------------- options, defined once
def test_library_config_is_derived_from_the_contract():
    from glfeat.config import PRESETS, ExtractConfig
    from glfeat_contract.options import PRESETS as PRESET_OPTIONS

    config_fields = {f.name: f.default for f in dataclasses.fields(ExtractConfig)}
    library = {name: spec.default for name, (_, spec) in specs(ExtractOptions).items() if spec.library}
    assert {k: config_fields[k] for k in library} == library
    assert set(config_fields) - set(library) == {"subpixel_temperature", "precision"}
    assert set(PRESETS) == set(PRESET_OPTIONS)
    for name, opts in PRESET_OPTIONS.items():
        assert PRESETS[name] == ExtractConfig().replace(**opts.changes(library_only=True))
    # the same bounds: what the contract refuses, the library refuses, naming the option
    for name, (kind, spec) in specs(ExtractOptions).items():
        if spec.library and kind is int and spec.high is not None:
            with pytest.raises(ValueError, match=name):
                ExtractConfig().replace(**{name: int(spec.high) + 1})
            with pytest.raises(ValueError, match=name):
                ExtractOptions(**{name: int(spec.high) + 1})


def test_service_query_parameters_are_derived_from_the_contract():
    from glfeat_service import Settings, create_app

    doc = create_app(Settings(warmup=False)).openapi()

    def params(path: str) -> dict[str, dict]:
        return {p["name"]: p for p in doc["paths"][path]["post"]["parameters"] if p["in"] == "query"}

    extract = params("/extract")
    expected = {name: spec for name, (_, spec) in specs(ExtractOptions).items() if spec.query}
    assert set(extract) == set(expected)
    assert params("/extract/batch").keys() == extract.keys()
    for name, spec in expected.items():
        assert extract[name]["description"] == spec.doc
    schema = extract["nms_radius"]["schema"]["anyOf"][0]
    assert (schema["minimum"], schema["maximum"]) == (0, 16)
    match = params("/match")
    assert set(match) == (set(expected) - {"descriptor_dtype"}) | set(specs(MatchOptions))
    assert match["ratio"]["schema"]["anyOf"][0]["exclusiveMinimum"] == 0


def test_client_options_and_flags_are_derived_from_the_contract():
    from glfeat_client import ExtractOptions as ClientOptions
    from glfeat_client.cli import build_parser

    assert issubclass(ClientOptions, ExtractOptions)
    assert set(specs(ClientOptions)) == set(specs(ExtractOptions)) | {"downscale_upload"}
    extract = build_parser()._subparsers._group_actions[0].choices["extract"]
    helps = {a.dest: a.help for a in extract._actions}
    for name, (_, spec) in specs(ClientOptions).items():
        assert helps[name] == spec.doc
    assert ClientOptions(scales="1,0.5").query() == {"scales": "1.0,0.5"}
    assert ClientOptions(resize=640, downscale_upload=True).query() == {"resize": "640"}


@pytest.mark.parametrize(
    "cls, name, value",
    [
        (ExtractOptions, "max_keypoints", -1),
        (ExtractOptions, "detection_threshold", 1.5),
        (ExtractOptions, "detection_threshold", float("nan")),
        (ExtractOptions, "subpixel", 1),
        (ExtractOptions, "resize", 31),
        (ExtractOptions, "scales", (1.0, 1.0)),
        (ExtractOptions, "descriptor_dtype", "float64"),
        (MatchOptions, "ratio", 0.0),
        (MatchOptions, "geometry", "affine"),
    ],
)
def test_contract_rejects_values_out_of_bounds_naming_the_option(cls, name, value):
    with pytest.raises(ValueError, match=name) as info:
        cls(**{name: value})
    assert info.value.name == name
