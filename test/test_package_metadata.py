"""The ament_python metadata agrees with the code: package.xml, setup.py, setup.cfg, resource marker.

setup.py is read with ``ast`` (never executed); sources are scanned with ``ast`` for their imports, so the checks
need neither ROS nor the heavy dependencies. Entry points and CLI commands whose module file is not written yet
are reported as warnings (pytest's warnings summary lists them); a module that exists but lacks its function fails.
"""
import ast
import configparser
import importlib
import importlib.util
import re
import sys
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SOURCE_PACKAGES = ("rdmnet_core", "rdmnet_ros")
SCANNED_DIRS = SOURCE_PACKAGES + ("launch",)  # launch files are installed and imported by ros2 launch

# Import names that are ROS packages (besides every *_msgs / *_srvs / *_interfaces / *_actions package).
ROS_PACKAGES = {
    "rclpy", "rcl_interfaces", "builtin_interfaces", "tf2_ros", "tf2_py", "tf2_geometry_msgs", "launch", "launch_ros",
    "launch_testing", "launch_testing_ros", "ament_index_python", "rosbag2_py", "message_filters",
    "rosidl_runtime_py", "sensor_msgs_py", "diagnostic_updater", "ros2cli", "rosgraph_msgs", "rpyutils",
}
ROS_SUFFIX = re.compile(r"_(msgs|srvs|interfaces|actions)$")

# install_requires name -> acceptable package.xml keys (rosdep keys; "-pip" keys for PyPI-only packages).
ROSDEP_ALIASES = {"pyyaml": ["python3-yaml"], "torch": ["python3-torch", "python3-pytorch-pip"]}


# ------------------------------------------------------------------------------------------------ parsing
@dataclass(frozen=True)
class Glob:
    pattern: str


def _eval(node, env):
    """Evaluate the literal subset of Python that setup.py uses (constants, names, +, lists, dicts, glob())."""
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.Name):
        if node.id not in env:
            raise ValueError(f"setup.py: name {node.id!r} is not a module-level constant")
        return env[node.id]
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        return _eval(node.left, env) + _eval(node.right, env)
    if isinstance(node, (ast.List, ast.Tuple)):
        return [_eval(e, env) for e in node.elts]
    if isinstance(node, ast.Dict):
        return {_eval(k, env): _eval(v, env) for k, v in zip(node.keys, node.values)}
    if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "glob" and len(node.args) == 1:
        return Glob(_eval(node.args[0], env))
    if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "find_packages":
        return None  # checked by installing, not here
    raise ValueError(f"setup.py: cannot evaluate {ast.dump(node)[:80]} statically")


@pytest.fixture(scope="module")
def setup_kwargs():
    tree = ast.parse((REPO / "setup.py").read_text())
    env = {}
    for stmt in tree.body:
        if isinstance(stmt, ast.Assign) and len(stmt.targets) == 1 and isinstance(stmt.targets[0], ast.Name):
            try:
                env[stmt.targets[0].id] = _eval(stmt.value, env)
            except ValueError:
                pass
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", None) == "setup"]
    assert len(calls) == 1, "setup.py must call setup() exactly once"
    return {kw.arg: _eval(kw.value, env) for kw in calls[0].keywords}


@pytest.fixture(scope="module")
def package_xml():
    root = ET.parse(REPO / "package.xml").getroot()
    return root


def _xml_deps(root, *tags):
    return {e.text.strip() for tag in tags for e in root.findall(tag)}


def _module_file(module: str):
    base = REPO.joinpath(*module.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _top_level_names(tree: ast.Module):
    names = set()
    for stmt in tree.body:
        if isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(stmt.name)
        elif isinstance(stmt, ast.Assign):
            names.update(t.id for t in stmt.targets if isinstance(t, ast.Name))
        elif isinstance(stmt, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in stmt.names)
    return names


def _imports(tree: ast.Module, top_level_only=False):
    """Absolute top-level module names imported (optionally only by module-level statements)."""
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found


def _source_files():
    for d in SCANNED_DIRS:
        yield from sorted((REPO / d).rglob("*.py"))


# ------------------------------------------------------------------------------------------------ package.xml
def test_package_xml_format_and_build_type(package_xml, setup_kwargs):
    assert package_xml.tag == "package" and package_xml.get("format") == "3"
    assert package_xml.findtext("name") == setup_kwargs["name"] == "rdmnet_ros"
    assert package_xml.findtext("version") == setup_kwargs["version"]
    assert package_xml.findtext("export/build_type") == "ament_python"
    for tag in ("description", "maintainer", "license"):
        assert (package_xml.findtext(tag) or "").strip(), f"package.xml needs a non-empty <{tag}>"
    assert package_xml.find("maintainer").get("email"), "package.xml <maintainer> needs an email attribute"


def test_version_matches_code(setup_kwargs):
    tree = ast.parse((REPO / "rdmnet_core" / "__init__.py").read_text())
    versions = [s.value.value for s in tree.body if isinstance(s, ast.Assign)
                and any(getattr(t, "id", None) == "__version__" for t in s.targets)]
    assert versions == [setup_kwargs["version"]]


def test_exec_depends_cover_ros_imports(package_xml):
    declared = _xml_deps(package_xml, "exec_depend", "depend")
    used = {}
    for path in _source_files():
        for name in _imports(ast.parse(path.read_text(), str(path))):
            if name in ROS_PACKAGES or ROS_SUFFIX.search(name):
                used.setdefault(name, []).append(str(path.relative_to(REPO)))
    missing = {name: files for name, files in used.items() if name not in declared}
    assert not missing, f"ROS packages imported but not <exec_depend>ed in package.xml: {missing}"


def test_exec_depends_cover_install_requires(package_xml, setup_kwargs):
    """rosdep installs package.xml dependencies, pip installs install_requires: both must name every library."""
    declared = _xml_deps(package_xml, "exec_depend", "depend")
    missing = []
    for req in setup_kwargs["install_requires"]:
        name = re.split(r"[<>=!~\[; ]", req, maxsplit=1)[0].strip().lower().replace("_", "-")
        if name == "setuptools":
            continue
        keys = ROSDEP_ALIASES.get(name, [f"python3-{name}", f"python3-{name}-pip"])
        if not declared.intersection(keys):
            missing.append(f"{req} (expected one of {keys})")
    assert not missing, f"install_requires without a package.xml <exec_depend>: {missing}"


# ------------------------------------------------------------------------------------------------ setup.py
def _importable(tree: ast.Module) -> bool:
    """True when every module-level import of a module can be found here (then importing it is safe)."""
    for name in _imports(tree, top_level_only=True):
        if name in ("__future__",) or name in sys.builtin_module_names:
            continue
        if importlib.util.find_spec(name) is None:
            return False
    return True


def _check_target(module: str, func: str, what: str):
    """None if fine, a message if the module exists without ``func``; raises nothing. Missing file -> 'missing'."""
    path = _module_file(module)
    if path is None:
        return "missing"
    tree = ast.parse(path.read_text(), str(path))
    if func not in _top_level_names(tree):
        return f"{what}: {path.relative_to(REPO)} defines no top-level {func!r}"
    if _importable(tree):
        obj = getattr(importlib.import_module(module), func, None)
        if not callable(obj):
            return f"{what}: {module}.{func} is not callable after import"
    return None


def test_console_scripts_targets_exist(setup_kwargs):
    scripts = setup_kwargs["entry_points"]["console_scripts"]
    assert scripts, "no console_scripts"
    problems = []
    for entry in scripts:
        name, _, target = (s.strip() for s in entry.partition("="))
        module, _, func = target.partition(":")
        assert name and module and func, f"malformed console_scripts entry {entry!r}"
        result = _check_target(module, func, f"console script {name!r}")
        if result == "missing":
            problems.append(f"console script {name!r}: its module {module} does not exist ({target})")
        elif result:
            problems.append(result)
    assert not problems, problems
    assert any(e.startswith("rdmnet ") or e.startswith("rdmnet=") for e in scripts)


def test_cli_command_modules_expose_the_protocol():
    """Every rdmnet sub-command of cli.COMMANDS has its module, with add_arguments(parser) and main(args)."""
    tree = ast.parse((REPO / "rdmnet_core" / "cli.py").read_text())
    table = next(s.value for s in tree.body if isinstance(s, ast.Assign)
                 and any(getattr(t, "id", None) == "COMMANDS" for t in s.targets))
    commands = _eval(table, {})
    problems = []
    for name, (module, _help) in commands.items():
        path = _module_file(module)
        if path is None:  # cli.py would refuse to start (exit 3); the suite fails first
            problems.append(f"command {name!r}: its module {module} does not exist")
            continue
        defined = _top_level_names(ast.parse(path.read_text(), str(path)))
        problems += [f"command {name!r}: {module} lacks {f}()" for f in ("add_arguments", "main") if f not in defined]
    assert not problems, problems
    assert {"demo", "replay", "play", "simulate", "train", "export", "evaluate", "benchmark", "compare"} <= \
        set(commands), "a documented command is missing from cli.COMMANDS"


def test_data_files_exist(setup_kwargs):
    data_files = setup_kwargs["data_files"]
    by_dest = {dest: sources for dest, sources in data_files}
    name = setup_kwargs["name"]
    assert by_dest["share/ament_index/resource_index/packages"] == [f"resource/{name}"]
    assert (REPO / "resource" / name).is_file(), "ament index marker resource/<package> missing"
    assert "package.xml" in by_dest[f"share/{name}"]
    empty_globs = []
    for dest, sources in data_files:
        assert dest.startswith((f"share/{name}", "share/ament_index/")), f"data_files destination {dest!r}"
        if isinstance(sources, Glob):
            if not list(REPO.glob(sources.pattern)):
                empty_globs.append(sources.pattern)
            continue
        for src in sources:
            assert (REPO / src).is_file(), f"data_files source {src!r} (-> {dest}) does not exist"
    assert "config/*.yaml" not in empty_globs, "config/*.yaml matches no file: no configs would be installed"
    assert any(isinstance(s, Glob) and s.pattern == "config/*.yaml" for _, s in data_files)
    if empty_globs:
        warnings.warn(f"data_files globs that install nothing yet: {empty_globs}", stacklevel=1)


def test_setup_cfg_script_dirs(setup_kwargs):
    """ros2 run looks for executables in lib/<package>."""
    cfg = configparser.ConfigParser()
    assert cfg.read(REPO / "setup.cfg")
    name = setup_kwargs["name"]
    assert cfg.get("develop", "script_dir") == f"$base/lib/{name}"
    assert cfg.get("install", "install_scripts") == f"$base/lib/{name}"
