"""docs/architecture: every module the picture's source and the document's change map name
exists (neither can drift into naming files that were moved or removed), the rendered picture is
there, and every import of every component, those inside functions too, goes the way the
document says."""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SOURCE = REPO / "docs" / "architecture" / "architecture.dot"
DOCUMENT = REPO / "docs" / "architecture.md"
COMPONENTS = ("activeface", "client", "robots", "server", "sim", "training")


def test_every_module_the_picture_names_exists() -> None:
    text = SOURCE.read_text().replace("\\n", " ")
    named = set(re.findall(r"[\w/]+\.py|\b\w+/(?=[\s\"])", text))
    assert len(named) > 20
    paths = {p.relative_to(REPO).as_posix() for c in COMPONENTS for p in (REPO / c).rglob("*")}
    paths |= {*COMPONENTS, "models", "deploy"}
    for name in named:
        name = name.rstrip("/")
        assert name in paths or any(p.endswith("/" + name) for p in paths), name
    assert (SOURCE.parent / "architecture.png").read_bytes()[:4] == b"\x89PNG"


def _sections() -> dict[str, str]:
    """The document's ``## `` sections by heading."""
    parts = re.split(r"^## (.+)$", DOCUMENT.read_text(), flags=re.M)
    return dict(zip(parts[1::2], parts[2::2], strict=True))


def _named_files(heading: str, text: str) -> Iterator[tuple[str, Path, str | None]]:
    """(as written, the file, a class or function it must define) for each path in backticks:
    ``x.py``, ``folder/``, or ``module.Name`` (``robots/frames.HiresQueryable``). A component's
    section names files in its folder unless the path starts with a top-level folder."""
    component = re.fullmatch(r"`(\w+)/`:.*", heading)
    tops = {p.name for p in REPO.iterdir() if p.is_dir()}
    for token in re.findall(r"`([\w./]+)`", text):
        attribute = re.fullmatch(r"((?:\w+/)+\w+)\.([A-Z]\w*)", token)
        path = f"{attribute[1]}.py" if attribute else token
        if not path.endswith((".py", "/")):
            continue  # a name, a key, a setting
        if component and path.split("/")[0] not in tops:
            path = f"{component[1]}/{path}"
        yield token, REPO / path, attribute[2] if attribute else None


def test_every_file_the_change_map_names_exists() -> None:
    """The component sections and "Where a change goes": each file or folder they name in
    backticks is there, and each ``module.Name`` is defined in its module."""
    sections = _sections()
    mapped = {h: s for h, s in sections.items() if h == "Where a change goes" or ":" in h}
    assert len(mapped) == 7, sorted(sections)  # six components and the change map
    checked = 0
    for heading, text in mapped.items():
        for token, path, name in _named_files(heading, text):
            where = f"docs/architecture.md, {heading!r}: `{token}`"
            assert path.exists(), f"{where} names {path.relative_to(REPO)}, which is not there"
            if name is not None:
                assert re.search(rf"^(class|def) {name}\b", path.read_text(), re.M), where
            checked += 1
    assert checked > 60


# -- the import direction (docs/architecture.md) ------------------------------------------------

#: Component -> the other components all of its modules may import (``activeface`` is the
#: shared layer).
MAY_IMPORT: dict[str, set[str]] = {
    "activeface": set(),
    "server": {"activeface"},
    "client": {"activeface"},
    "sim": {"activeface", "server"},
    "robots": {"activeface"},
    "training": {"activeface", "server", "client", "sim", "robots"},
}

#: The folders installed into ``activeface`` besides the components: package data of the shared
#: layer (``models/``: the shipped policies that ``activeface/policies.py`` finds).
SHARED_DATA = ("models",)


@dataclass(frozen=True)
class Allowed:
    """What the document allows one file (``where``: a path) or every file of a component
    (``where``: its folder and a slash) beyond :data:`MAY_IMPORT`: ``module`` and what lies
    under it; only inside a function when ``lazy`` (never when the file is imported)."""

    where: str
    module: str
    lazy: bool = False


ALLOWED = (
    # activeface.cli is the only module that imports every component: their commands.py.
    *(Allowed("activeface/cli.py", f"activeface.{c}.commands") for c in COMPONENTS[1:]),
    # activeface/people.py's lazy build: ensure_people builds missing people.
    Allowed("activeface/people.py", "activeface.sim.humans", lazy=True),
    # The client: the server's wire modules, the server's `gallery copy` action, and the stack's
    # simulator (the gallery images it renders for the people it enrols).
    Allowed("client/", "activeface.server.schemas"),
    Allowed("client/", "activeface.server.imaging"),
    Allowed("client/commands.py", "activeface.server.commands"),
    Allowed("client/stack.py", "activeface.sim", lazy=True),
)


@dataclass(frozen=True)
class Import:
    line: int
    module: str  # absolute; "?" when the source does not say (importlib with a computed name)
    lazy: bool  # inside a function


def module_name(path: Path) -> str:
    """The installed name of the module at ``path`` (relative to the repository)."""
    parts = list(path.with_suffix("").parts)
    parts = parts[1:] if parts[0] == "activeface" else parts
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["activeface", *parts])


def _importlib_target(node: ast.Call) -> str | None:
    """The module an ``importlib.import_module(...)`` / ``__import__(...)`` call names (a
    relative name joined to its ``package=``), "?" when it is computed; None for other calls."""
    name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
    if name not in ("import_module", "__import__"):
        return None
    literal = node.args[0] if node.args else None
    if not (isinstance(literal, ast.Constant) and isinstance(literal.value, str)):
        return "?"
    name = literal.value.lstrip(".")
    level = len(literal.value) - len(name)
    if not level:
        return name
    package = next((k.value for k in node.keywords if k.arg == "package"), None)
    if not (isinstance(package, ast.Constant) and isinstance(package.value, str)):
        return "?"
    return _relative(package.value, level, name)


def _relative(package: str, level: int, name: str | None) -> str:
    """``from .(level dots)name import ...`` inside ``package``, as an absolute name."""
    parts = package.split(".")
    return ".".join([*parts[: len(parts) - level + 1], *([name] if name else [])])


class _Imports(ast.NodeVisitor):
    """Every import of one module's source: ``import x``, ``from x import y`` (``x.y`` when
    that is a module of ``known``), relative ones resolved, and importlib calls; at module
    level, in classes, and inside functions (lazy)."""

    def __init__(self, module: str, is_package: bool, known: set[str]) -> None:
        self.package = module if is_package else module.rpartition(".")[0]
        self.known = known
        self.found: list[Import] = []
        self._depth = 0

    def _function(self, node: ast.AST) -> None:
        self._depth += 1
        self.generic_visit(node)
        self._depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def _add(self, node: ast.AST, module: str) -> None:
        self.found.append(Import(getattr(node, "lineno", 0), module, self._depth > 0))

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(node, alias.name)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        base = _relative(self.package, node.level, node.module) if node.level else node.module
        assert base is not None
        for alias in node.names:
            child = f"{base}.{alias.name}"
            self._add(node, child if child in self.known else base)

    def visit_Call(self, node: ast.Call) -> None:
        target = _importlib_target(node)
        if target is not None:
            self._add(node, target)
        self.generic_visit(node)


def imports_of(source: str, module: str, is_package: bool, known: set[str]) -> list[Import]:
    visitor = _Imports(module, is_package, known)
    visitor.visit(ast.parse(source))
    return visitor.found


def component_of(module: str) -> str | None:
    """The component ``module`` belongs to; None outside activeface (the standard library,
    third-party packages)."""
    parts = module.split(".")
    if parts[0] != "activeface":
        return None
    return parts[1] if len(parts) > 1 and parts[1] in COMPONENTS else "activeface"


def _sources() -> Iterator[tuple[str, Path]]:
    for folder in (*COMPONENTS, *SHARED_DATA):
        for path in sorted((REPO / folder).rglob("*.py")):
            yield ("activeface" if folder in SHARED_DATA else folder), path.relative_to(REPO)


def _covers(rule: Allowed, where: Path, component: str, found: Import) -> bool:
    here = rule.where in (where.as_posix(), f"{component}/")
    under = found.module == rule.module or found.module.startswith(rule.module + ".")
    return here and under and (found.lazy or not rule.lazy)


def _allowed(where: Path, component: str, found: Import) -> bool:
    target = component_of(found.module)
    if target is None or target == component or target in MAY_IMPORT[component]:
        return True
    return any(_covers(rule, where, component, found) for rule in ALLOWED)


def import_violations() -> list[str]:
    """``path:line: imports module`` for every import against the document's direction."""
    sources = list(_sources())
    known = {module_name(path) for _, path in sources}
    found = []
    for component, path in sources:
        module = module_name(path)
        for imported in imports_of(
            (REPO / path).read_text(), module, path.name == "__init__.py", known
        ):
            if imported.module == "?":
                found.append(f"{path}:{imported.line}: an import whose module is computed")
            elif not _allowed(path, component, imported):
                where = "inside a function" if imported.lazy else "at module level"
                found.append(f"{path}:{imported.line}: imports {imported.module} ({where})")
    return list(dict.fromkeys(found))  # one line per import statement, not per name


def test_every_import_goes_the_documented_way() -> None:
    """docs/architecture.md: `activeface` imports no component (its exceptions in ALLOWED),
    `server` only `activeface`, `client` `activeface` and the server's wire modules, `sim`
    `activeface` and `server`, `robots` only `activeface`, `training` every one."""
    assert {component for component, _ in _sources()} == set(COMPONENTS)  # the walk found them
    violations = import_violations()
    assert not violations, "imports against docs/architecture.md:\n" + "\n".join(violations)


def test_the_import_walk_sees_every_kind_of_import() -> None:
    """The walk itself: each way of importing is found, resolved and marked lazy or not, and a
    lazy-only exception does not cover the same import at module level."""
    source = """
import activeface.sim.world as world
from .. import client
from .schemas import Face
from activeface.server import recognizer


class Thing:
    from activeface.robots import camera


def later():
    from activeface.training.train import train
    import importlib
    importlib.import_module("activeface.sim.env")
    importlib.import_module(".humans", package="activeface.sim")
    importlib.import_module(name)
"""
    known = {"activeface.client", "activeface.server.recognizer", "activeface.robots.camera"}
    found = imports_of(source, "activeface.server.thing", False, known)
    assert [(i.module, i.lazy) for i in found] == [
        ("activeface.sim.world", False),
        ("activeface.client", False),
        ("activeface.server.schemas", False),
        ("activeface.server.recognizer", False),
        ("activeface.robots.camera", False),  # a class body runs at import
        ("activeface.training.train", True),
        ("importlib", True),
        ("activeface.sim.env", True),
        ("activeface.sim.humans", True),
        ("?", True),
    ]
    people = Path("activeface/people.py")
    assert _allowed(people, "activeface", Import(1, "activeface.sim.humans.mesh", lazy=True))
    assert not _allowed(people, "activeface", Import(1, "activeface.sim.humans", lazy=False))
    assert not _allowed(people, "activeface", Import(1, "activeface.sim.world", lazy=True))
    assert not _allowed(Path("server/keys.py"), "server", Import(1, "activeface.sim", lazy=True))
