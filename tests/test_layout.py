"""The house rules of the code's layout, read from the source: no import circles, each
subpackage imports only the layers below it (docs/architecture.md), the model reaches no
file reader, no app imports another app, no long functions or modules in the package or
in experiments/. (Cheap: the files are parsed once, nothing is imported.)"""

import ast
import functools
import pathlib
import subprocess
import sys

from jaxnerf.nerf.samplers import sampler_options

REPO = pathlib.Path(__file__).resolve().parents[1]
# The command-line apps; the sweep package counts as one app.
APPS = {
    "jaxnerf.train", "jaxnerf.eval", "jaxnerf.render", "jaxnerf.check", "jaxnerf.lpips_weights",
    "jaxnerf.mesh", "jaxnerf.view", "jaxnerf.capture",
    "jaxnerf.sweep", "experiments.sweep",
    "experiments.benchmark", "experiments.paper_table",
    "experiments.findings", "experiments.capture_check",
    "experiments.viewer_overhead", "experiments.views_picture", "experiments.spiral_picture",
    "experiments.ray_cluster", "experiments.ray_listening", "experiments.device_memory",
    "experiments.backdrop_scene",
    "experiments.photo_backdrop_scene", "experiments.thinned_scene",
}
# What each part of the package may import besides itself, from the ground up (the apps,
# at the top, may import any part). The ground: errors, then config, then devices.
LAYERS = {
    "jaxnerf.errors": set(),
    "jaxnerf.config": {"jaxnerf.errors"},
    "jaxnerf.devices": {"jaxnerf.errors", "jaxnerf.config"},
    "jaxnerf.metrics": {"jaxnerf.errors"},
    "jaxnerf.nerf": {"jaxnerf.errors", "jaxnerf.config", "jaxnerf.devices"},
    "jaxnerf.scenes": {"jaxnerf.errors", "jaxnerf.config", "jaxnerf.nerf"},
    "jaxnerf.export": {"jaxnerf.errors", "jaxnerf.config", "jaxnerf.nerf", "jaxnerf.scenes"},
    "jaxnerf.training": {"jaxnerf.errors", "jaxnerf.config", "jaxnerf.devices", "jaxnerf.metrics",
                         "jaxnerf.nerf", "jaxnerf.scenes"},
    "jaxnerf.runs": {"jaxnerf.errors", "jaxnerf.config", "jaxnerf.devices", "jaxnerf.metrics",
                     "jaxnerf.nerf", "jaxnerf.scenes", "jaxnerf.export", "jaxnerf.training"},
    # What the sweep's reports and the figure scripts share; a private network's host.
    "jaxnerf.reports": {"jaxnerf.errors", "jaxnerf.config", "jaxnerf.nerf"},
    "jaxnerf.hosts": set(),
    "jaxnerf.viewer": {"jaxnerf.errors", "jaxnerf.config", "jaxnerf.devices", "jaxnerf.nerf",
                       "jaxnerf.scenes", "jaxnerf.export"},
}  # fmt: skip
# The config's own modules beside config.py, and each layer's options module (the
# fields it reads, declared beside its code): all of them the config's part, below
# every layer, whatever folder they sit in.
CONFIG_MODULES = {"jaxnerf.option_rules", "jaxnerf.config_flags",
                  "jaxnerf.nerf.samplers.sampler_kind"}  # fmt: skip
# What an options module may import: the errors, the rules and the other options.
OPTIONS_MAY_IMPORT = {"jaxnerf.errors", "jaxnerf.option_rules",
                      "jaxnerf.nerf.samplers.sampler_kind"}  # fmt: skip
# Where files are read: the scene readers and a run's folder.
FILE_READERS = ("jaxnerf.scenes", "jaxnerf.runs")
MAX_FUNCTION_LINES = 80
MAX_MODULE_LINES = 500
# Modules allowed past MAX_MODULE_LINES, each for what makes it long.
LONG_MODULES: dict[str, str] = {}


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@functools.cache  # Parsed once for all the tests, which only read the trees.
def _sources() -> dict[str, ast.Module]:
    files = sorted((REPO / "jaxnerf").rglob("*.py")) + sorted((REPO / "experiments").rglob("*.py"))
    return {_module_name(p): ast.parse(p.read_text(), str(p)) for p in files}


def _imports(tree: ast.Module, modules: set[str]) -> set[str]:
    """The project modules a module imports, anywhere in it (function bodies too)."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        else:
            continue
        found.update(name for name in names if name in modules)
    return found


def _graph() -> dict[str, set[str]]:
    sources = _sources()
    modules = set(sources)
    return {name: _imports(tree, modules) - {name} for name, tree in sources.items()}


def _closure(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for dep in graph[todo.pop()]:
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return seen


def _app_of(module: str) -> str | None:
    return next((app for app in APPS if module == app or module.startswith(app + ".")), None)


def test_no_import_circles():
    graph = _graph()
    # A package's __init__ re-exporting its submodules is no circle of files.
    edges = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in graph.items()}
    circles = [m for m in edges if m in _closure(edges, m)]
    assert not circles, f"modules on an import circle: {circles}"


def _is_options(module: str) -> bool:
    return module.startswith("jaxnerf.") and module.endswith("_options")


def _part_of(module: str) -> str | None:
    if module in CONFIG_MODULES or _is_options(module):
        return "jaxnerf.config"
    return next((p for p in LAYERS if module == p or module.startswith(p + ".")), None)


def test_an_options_module_imports_only_the_rules_and_other_options():
    """So that the config is built before any layer's code (and jax) is imported."""
    graph = _graph()
    options = [m for m in graph if _is_options(m)]
    assert len(options) >= 10, options
    wrong = {m: sorted(d for d in graph[m] if d not in OPTIONS_MAY_IMPORT and not _is_options(d)
                       and not any(m2.startswith(d + ".") for m2 in options))
             for m in options}  # fmt: skip
    assert not any(wrong.values()), wrong


def test_building_the_config_imports_no_jax():
    done = subprocess.run(
        [sys.executable, "-c", "import sys, jaxnerf.config_flags; "
         "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'flax', 'numpy')))"],
        capture_output=True, text=True, check=True, cwd=REPO,
    )  # fmt: skip
    assert done.stdout.strip() == "[]", done.stdout


def test_every_module_of_the_package_is_an_app_or_in_a_layer():
    strays = [m for m in _sources() if m.startswith("jaxnerf.") and not (_part_of(m) or _app_of(m))]
    assert not strays, strays


def test_each_part_imports_only_the_layers_below_it():
    crossings = [
        (module, dep)
        for module, deps in _graph().items()
        if _part_of(module)
        # `from jaxnerf import config` imports jaxnerf.config (the package is no import).
        for dep in deps
        if not any(other.startswith(dep + ".") for other in deps)
        if _part_of(dep) != _part_of(module) and _part_of(dep) not in LAYERS[_part_of(module)]
    ]
    assert not crossings, crossings


def test_the_model_reaches_no_file_reader():
    graph = _graph()
    for module in [m for m in graph if m.startswith("jaxnerf.nerf")] + ["jaxnerf.devices"]:
        reached = {m for m in _closure(graph, module)
                   if m.startswith(FILE_READERS) and _part_of(m) != "jaxnerf.config"}  # fmt: skip
        assert not reached, (module, sorted(reached))


def test_no_app_imports_another_app():
    graph = _graph()
    crossings = [
        (module, dep)
        for module, deps in graph.items()
        for dep in deps
        if _app_of(dep) and _app_of(dep) != _app_of(module)
    ]
    assert not crossings, crossings


def test_no_function_in_the_package_or_the_experiments_is_over_80_lines():
    # ast.walk reaches methods and nested functions too.
    long = [
        (name, node.name, node.end_lineno - node.lineno + 1)
        for name, tree in _sources().items()
        for node in ast.walk(tree)
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not long, long


def test_no_module_in_the_package_or_the_experiments_is_over_500_lines():
    sizes = {
        _module_name(p): len(p.read_text().splitlines())
        for p in [*(REPO / "jaxnerf").rglob("*.py"), *(REPO / "experiments").rglob("*.py")]
    }
    long = {name: n for name, n in sizes.items() if n > MAX_MODULE_LINES}
    assert set(long) <= set(LONG_MODULES), {n: long[n] for n in set(long) - set(LONG_MODULES)}
    # An exception that no longer needs to be one goes.
    assert set(LONG_MODULES) <= set(long), set(LONG_MODULES) - set(long)


def test_the_architecture_page_names_every_module_of_the_package():
    page = (REPO / "docs" / "architecture.md").read_text()
    modules = sorted(p.relative_to(REPO).as_posix() for p in (REPO / "jaxnerf").rglob("*.py"))
    unnamed = [m for m in modules if not m.endswith("__init__.py") and f"`{m}`" not in page]
    assert not unnamed, f"docs/architecture.md does not name {unnamed}"


# The one module that maps a sampler's name to its implementation.
SAMPLER_REGISTRY = "jaxnerf.nerf.samplers.registry"


def _sampler_name_tests(tree: ast.Module) -> list[int]:
    """Lines comparing something named *sampler with a string, or a string naming a
    sampler with anything (== != in, not in)."""
    names = set(tuple(sampler_options.KINDS))
    lines = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Compare):
            continue
        sides = [node.left, *node.comparators]
        named = any(
            (isinstance(s, ast.Attribute) and s.attr == "sampler")
            or (isinstance(s, ast.Name) and s.id == "sampler")
            or (isinstance(s, ast.Subscript) and isinstance(s.slice, ast.Constant)
                and s.slice.value == "sampler")
            for s in sides
        )  # fmt: skip
        literal = any(isinstance(s, ast.Constant) and s.value in names for s in sides)
        if literal or (named and any(isinstance(s, ast.Constant | ast.Tuple) for s in sides)):
            lines.append(node.lineno)
    return lines


def test_no_code_outside_the_registry_tests_which_sampler_a_config_names():
    """What differs between samplers is asked of the sampler (jaxnerf/nerf/samplers/),
    so that adding one is one module and its name."""
    found = {m: lines for m, tree in _sources().items() if m != SAMPLER_REGISTRY
             and (lines := _sampler_name_tests(tree))}  # fmt: skip
    assert not found, f"sampler names tested outside {SAMPLER_REGISTRY}: {found}"


# The samplers' network keys, which only the samplers (and the hierarchical sampler's
# plain reference, its second code path) may name.
NETWORK_KEYS = {"fine", "coarse", "field"}


def _network_keys_named(tree: ast.Module) -> list[int]:
    """Lines that index with, list or compare a network key."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Subscript):
            values = [node.slice]
        elif isinstance(node, ast.Tuple | ast.List | ast.Set):
            values = node.elts
        elif isinstance(node, ast.Compare):
            values = [node.left, *node.comparators]
        else:
            continue
        if any(isinstance(v, ast.Constant) and v.value in NETWORK_KEYS for v in values):
            lines.append(node.lineno)
    return lines


def test_no_code_outside_the_samplers_names_a_network_key():
    """The mesh export and the others ask the sampler (Sampler.scene_network)."""
    allowed = ("jaxnerf.nerf.samplers.", "jaxnerf.nerf.reference")
    found = {m: lines for m, tree in _sources().items()
             if m.startswith("jaxnerf.") and not m.startswith(allowed)
             and (lines := _network_keys_named(tree))}  # fmt: skip
    assert not found, found


def test_the_reports_and_the_viewer_know_every_sampler_by_its_kind():
    from jaxnerf.reports import sample_budgets
    from jaxnerf.viewer import sampler_controls

    kinds = set(sampler_options.KINDS.values())
    assert set(sample_budgets.BUDGETS) == kinds and set(sampler_controls.CONTROLS) == kinds
    assert [k.name for k, b in sample_budgets.BUDGETS.items() if b.in_the_paper] == [
        "hierarchical"
    ]


def test_every_sampler_name_has_its_implementation():
    from jaxnerf.nerf.samplers import registry

    assert tuple(registry.SAMPLERS) == tuple(sampler_options.KINDS)
    for name, sampler in registry.SAMPLERS.items():
        assert sampler.kind is sampler_options.KINDS[name]
        assert set(sampler.sums) >= {"acc_min", "acc_max"}


def test_nothing_in_the_package_imports_the_experiments():
    """jaxnerf/ installs alone (pip install .): experiments/ sits on top of it."""
    reaching = [
        (module, dep)
        for module, deps in _graph().items()
        if module.startswith("jaxnerf")
        for dep in deps
        if dep == "experiments" or dep.startswith("experiments.")
    ]
    assert not reaching, reaching
