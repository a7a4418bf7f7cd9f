"""Architecture guards: the public surface is pinned, and the layout's rules hold.

* ``midas_loss.__all__`` and the ``midas-loss`` subcommands, their flags and defaults are the
  user contract; a change to them must be deliberate (update the pins here and the changelog).
* Inside the package, a leading underscore means "used only inside this subpackage": no module
  imports a private name (or a private module) of another subpackage.
* The library layers never import the application layers (``cli``, ``toy``, ``adapters``).
* No import cycle between the package's modules, counting imports inside functions (they
  hide a cycle, they do not remove it) and under ``TYPE_CHECKING``.
* Modules stay small enough to read in one sitting.
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

import pytest

import midas_loss

PACKAGE = Path(midas_loss.__file__).resolve().parent
MAX_LINES = 420

PUBLIC_API = [
    "D1",
    "DEFAULT_MAX_MODES",
    "DME",
    "DownsampleTarget",
    "EPE",
    "GWCNET_WEIGHTS",
    "PCWNET_WEIGHTS",
    "PRESETS",
    "PSMNET_WEIGHTS",
    "ArgmaxDisparity",
    "BadPixelRate",
    "GenerationSummary",
    "LaplacianCE",
    "MidasTarget",
    "MixtureLaplacianCE",
    "OnlineTarget",
    "Preset",
    "RenderMixture",
    "SoftArgmin",
    "StereoMetrics",
    "StereoTargetDataset",
    "__version__",
    "argmax_disparity",
    "bad_pixel_rate",
    "cluster_modes",
    "count_modes",
    "d1",
    "dme",
    "downsample_target",
    "epe",
    "find_modes",
    "generate_targets",
    "laplacian_ce",
    "laplacian_log_normalizer",
    "load_target",
    "midas_target",
    "mixture_laplacian_ce",
    "official_label_correction",
    "paired_random_crop",
    "render_mixture",
    "save_target",
    "scale_target",
    "soft_argmin",
    "ADLTarget",
    "DISTILLATION_METHODS",
    "DistillationTarget",
    "DistributionCE",
    "TARGET_NAMES",
    "adl_target",
    "build_target",
    "distillation_target",
    "distribution_ce",
    "loss_for_target",
    "target_kind",
    "uses_members",
]

#: subcommand -> {longest option string: default}
CLI_OPTIONS = {
    "demo": {
        "--batch-size": None,
        "--dry-run": False,
        "--full": False,
        "--member-archs": None,
        "--member-seeds": None,
        "--member-steps": None,
        "--methods": None,
        "--no-figures": False,
        "--no-full": False,
        "--no-progress": False,
        "--out": None,
        "--quick": False,
        "--seeds": None,
        "--smoke": False,
        "--steps": None,
        "--study": False,
        "--train-pairs": None,
        "--width": None,
        "--workers": None,
    },
    "evaluate": {
        "--average": "images",
        "--dataset": None,
        "--decimals": 2,
        "--device": None,
        "--estimator": "dme",
        "--eth3d-gt-root": None,
        "--eth3d-root": None,
        "--json": None,
        "--kitti2012-root": None,
        "--kitti2015-root": None,
        "--limit": None,
        "--max-disp": None,
        "--middlebury-from-full": False,
        "--middlebury-resolution": "H",
        "--middlebury-root": None,
        "--model": None,
        "--no-progress": False,
        "--normalize": "imagenet",
        "--pad-to": 32,
        "--precision": "fp32",
        "--region": None,
    },
    "generate": {
        "--compress-level": 6,
        "--device": None,
        "--dry-run": False,
        "--dtype": "float16",
        "--ensemble": None,
        "--eps": None,
        "--keep-noise": False,
        "--label-scale": None,
        "--label-weight": None,
        "--limit": None,
        "--list": None,
        "--max-clusters": "==SUPPRESS==",
        "--max-modes": "==SUPPRESS==",
        "--min-pts": None,
        "--no-progress": False,
        "--normalize": "imagenet",
        "--out": None,
        "--overwrite": False,
        "--pad-to": 32,
        "--precision": "fp32",
        "--preset": None,
        "--radius": None,
        "--root": "",
        "--target": "midas",
        "--target-device": "auto",
        "--target-workers": None,
        "--sigma": None,
        "--num-bins": None,
        "--window": None,
        "--center-weight": None,
        "--scale": None,
        "--top-k": "==SUPPRESS==",
        "--verify": "full",
        "--workers": 2,
    },
}


#: Subpackages that are applications of the library; the library never imports them.
APPLICATIONS = ("cli", "toy", "adapters", "openstereo")


def test_public_api_is_pinned() -> None:
    assert sorted(midas_loss.__all__) == sorted(PUBLIC_API)
    for name in PUBLIC_API:
        assert hasattr(midas_loss, name), name


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    from midas_loss.cli import build_parser

    parser = build_parser()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(subs) == 1
    return dict(subs[0].choices)


def test_cli_subcommands_flags_and_defaults_are_pinned() -> None:
    got = {
        name: {
            max(a.option_strings, key=len): a.default
            for a in sub._actions
            if a.option_strings and a.dest != "help"
        }
        for name, sub in _subcommands().items()
    }
    assert got == CLI_OPTIONS


def _modules(root: Path = PACKAGE) -> list[Path]:
    return sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)


def _module_name(path: Path, root: Path = PACKAGE) -> list[str]:
    parts = [root.name, *path.relative_to(root).with_suffix("").parts]
    return parts[:-1] if parts[-1] == "__init__" else parts


def _imports(path: Path, root: Path = PACKAGE) -> list[tuple[list[str], str, int]]:
    """(absolute module parts, imported name or "", line) of every import of the package
    ``root`` in ``path``, at any depth (module level, functions, ``TYPE_CHECKING`` blocks)."""
    mod = _module_name(path, root)
    package = mod if path.name == "__init__.py" else mod[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                target = base + (node.module.split(".") if node.module else [])
            elif node.module and node.module.split(".")[0] == root.name:
                target = node.module.split(".")
            else:
                continue
            out.extend((target, alias.name, node.lineno) for alias in node.names)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == root.name:
                    out.append((alias.name.split("."), "", node.lineno))
    return out


def _private(part: str) -> bool:
    return part.startswith("_") and not (part.startswith("__") and part.endswith("__"))


def _subpackage(parts: list[str]) -> list[str]:
    """The package a module belongs to (itself for a package's __init__)."""
    return parts if (PACKAGE.joinpath(*parts[1:]) / "__init__.py").exists() else parts[:-1]


def test_no_private_name_crosses_a_subpackage() -> None:
    problems = []
    for path in _modules():
        mine = _subpackage(_module_name(path))
        for target, name, line in _imports(path):
            # a private module or name (below the top package) is owned by its subpackage
            owner = None
            for i, part in enumerate(target[1:], start=1):
                if _private(part) and part != "_version":
                    owner = target[:i]
                    break
            if owner is None and name and _private(name):
                owner = _subpackage(target)
            if owner is not None and mine[: len(owner)] != owner:
                where = path.relative_to(PACKAGE.parent)
                problems.append(f"{where}:{line} imports {'.'.join(target)}:{name}")
    assert not problems, "\n".join(problems)


def test_library_never_imports_applications() -> None:
    problems = []
    for path in _modules():
        mod = _module_name(path)
        if len(mod) > 1 and mod[1] in (*APPLICATIONS, "__main__"):
            continue
        for target, _, line in _imports(path):
            if len(target) > 1 and target[1] in APPLICATIONS:
                problems.append(
                    f"{path.relative_to(PACKAGE.parent)}:{line} imports {'.'.join(target)}"
                )
    assert not problems, "\n".join(problems)


def _import_graph(root: Path = PACKAGE) -> dict[str, dict[str, str]]:
    """Module -> {module it imports: "file:line" of the first such import}, over the modules of
    the package ``root``. ``from X import Y`` imports the module ``X.Y`` when there is one, else
    ``X``; a package is its ``__init__``. The parents a dotted import runs are not counted (every
    module would import its package's ``__init__``)."""
    names = {".".join(_module_name(p, root)): p for p in _modules(root)}
    graph: dict[str, dict[str, str]] = {}
    for name, path in names.items():
        edges = graph.setdefault(name, {})
        for target, imported, line in _imports(path, root):
            dotted = ".".join(target)
            to = f"{dotted}.{imported}" if f"{dotted}.{imported}" in names else dotted
            if to in names and to != name:
                edges.setdefault(to, f"{path.relative_to(root.parent)}:{line}")
    return graph


def _cycles(graph: dict[str, dict[str, str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (each is one or more import
    cycles), members sorted, in sorted order (Tarjan's algorithm, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return sorted(found)


def _describe(graph: dict[str, dict[str, str]], cycle: list[str]) -> str:
    inside = set(cycle)
    edges = [f"  {a} -> {b} ({where})" for a in cycle for b, where in sorted(graph[a].items()) if b in inside]
    return "import cycle among " + ", ".join(cycle) + ":\n" + "\n".join(edges)


def test_no_import_cycles() -> None:
    graph = _import_graph()
    assert "midas_loss.kernels.runtime" in graph["midas_loss.kernels.compile"]  # the graph is read
    problems = [_describe(graph, c) for c in _cycles(graph)]
    assert not problems, "\n".join(problems)


def test_the_cycle_check_sees_a_cycle_hidden_in_functions(tmp_path: Path) -> None:
    """A constructed package: a cycle closed by imports inside a function and a method, one
    through a package ``__init__``; a module that only imports into a cycle is not in it."""
    pkg = tmp_path / "fakepkg"
    (pkg / "sub").mkdir(parents=True)
    files = {
        "__init__.py": "",
        "a.py": "from .b import f\n",
        "b.py": "def f():\n    from . import a  # hidden in a function\n    return a\n",
        "c.py": "import fakepkg.a\nfrom fakepkg.sub import d\n",  # imports into the cycles only
        "sub/__init__.py": "from .d import g\n",
        "sub/d.py": "class G:\n    def m(self):\n        from ..e import h\n",
        "e.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .sub import g\n",
    }
    for name, text in files.items():
        (pkg / name).write_text(text)
    graph = _import_graph(pkg)
    assert graph["fakepkg.b"] == {"fakepkg.a": "fakepkg/b.py:2"}
    assert _cycles(graph) == [
        ["fakepkg.a", "fakepkg.b"],
        ["fakepkg.e", "fakepkg.sub", "fakepkg.sub.d"],
    ]
    assert "fakepkg.b -> fakepkg.a (fakepkg/b.py:2)" in _describe(graph, ["fakepkg.a", "fakepkg.b"])
    (pkg / "b.py").write_text("def f():\n    return 1\n")  # the cycle broken
    assert _cycles(_import_graph(pkg)) == [["fakepkg.e", "fakepkg.sub", "fakepkg.sub.d"]]


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_module_reads_in_one_sitting(path: Path) -> None:
    lines = len(path.read_text().splitlines())
    assert lines <= MAX_LINES, (
        f"{path.name}: {lines} lines (at most {MAX_LINES}); split it by concept"
    )
