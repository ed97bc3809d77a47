"""The project's structure, checked: imports point down the layers of docs/design.md, no module-level import
cycles, and every relative link in the README and docs/ points to a file that exists."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "robosteer"

# bottom to top; a module may import its own layer and the layers below (docs/design.md, "Layers")
LAYERS = [
    {"errors", "registry", "coords", "config", "dist", "runs", "progress", "hf_compat", "eval.stats"},
    {"envs", "actors", "memory"},
    {"planners"},
    {"rollout"},
    {"eval"},
    {"rl", "sft", "vla", "diffusion"},
    {"study"},
    {"cli", "__main__", "bench"},
]


def _module(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> int:
    rest = module.split(".")[1:]
    for depth in (2, 1):
        key = ".".join(rest[:depth])
        for i, names in enumerate(LAYERS):
            if key in names:
                return i
    raise AssertionError(f"{module} is in no layer: add its package to LAYERS and docs/design.md")


def _imports(path: Path, top_level_only: bool = False) -> list[str]:
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = []
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("robosteer."):
            out.append(node.module)
        elif isinstance(node, ast.Import):
            out += [a.name for a in node.names if a.name.startswith("robosteer.")]
    return out


def test_every_import_points_down_the_layers():
    upward = []
    for path in sorted(SRC.rglob("*.py")):
        me = _module(path)
        if me == "robosteer":
            continue
        for target in _imports(path):
            if _layer(target) > _layer(me):
                upward.append(f"{me} imports {target}")
    assert not upward, "\n".join(upward)


def test_no_module_level_import_cycles():
    mods = {_module(p): p for p in SRC.rglob("*.py")}
    graph = {m: {t for t in _imports(p, top_level_only=True) if t in mods} for m, p in mods.items()}

    def resolve(name: str) -> set[str]:  # importing a.b.c runs a/__init__ and a/b/__init__ too
        parts = name.split(".")
        return {".".join(parts[:k]) for k in range(2, len(parts) + 1)} & set(mods)

    graph = {m: set().union(*(resolve(t) for t in ts)) - {m} if ts else set() for m, ts in graph.items()}
    seen, stack, cycles = set(), [], []

    def visit(m: str) -> None:
        if m in stack:
            cycles.append(" -> ".join(stack[stack.index(m):] + [m]))
            return
        if m in seen:
            return
        seen.add(m)
        stack.append(m)
        for t in sorted(graph[m]):
            if not m.startswith(t + "."):  # a package importing its own submodules is how packages load
                visit(t)
        stack.pop()

    for m in sorted(graph):
        visit(m)
    assert not cycles, "\n".join(cycles)


def test_benchmarks_and_tests_reach_no_script_through_sys_path():
    for path in sorted((ROOT / "tests").glob("*.py")):
        if path.name == Path(__file__).name:
            continue
        text = path.read_text()
        assert "parents[1] / \"benchmarks\"))" not in text and "from bench_" not in text, path.name
    for path in sorted((ROOT / "benchmarks").glob("*.py")):
        assert "from bench_" not in path.read_text() and "import bench_" not in path.read_text(), path.name


LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def test_every_relative_link_in_the_readme_and_docs_points_to_a_file():
    pages = [ROOT / "README.md", ROOT / "benchmarks" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    broken = []
    for page in pages:
        text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)  # links inside code blocks are not links
        for target in LINK.findall(text):
            if re.match(r"[a-z]+://|mailto:|#", target):
                continue
            path = (page.parent / target.split("#")[0]).resolve()
            if not path.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, "\n".join(broken)
