"""The package graph of docs/architecture.md, measured from the code with grimp.

``python tools/archgraph.py`` prints the graph; ``--write`` puts it into docs/architecture.md between
its markers; ``--check`` exits 1 when the drawn graph differs from the code's (``make lint`` runs it).
Two graphs: the lower layers (their packages; the rig packages each their own), and the application
(its modules; the command line, ``labd.cli*`` and ``labd.commands``, as one), whose modules may import
any lower layer, so those edges are left out. An edge A → B means some module of A imports some module
of B. ``labd.core`` is imported by nearly everything, so its in-edges are left out too (the layers
contract keeps it importing nothing above it).
"""

from __future__ import annotations

import sys
from pathlib import Path

import grimp

ROOTS = ("labd", "hw", "rigs", "controllers", "logs", "sysid")
DOC = Path(__file__).resolve().parent.parent / "docs" / "architecture.md"
MARKERS = {
    "lower": ("<!-- lower layers graph: make architecture -->", "<!-- end of lower layers graph -->"),
    "application": ("<!-- application graph: make architecture -->", "<!-- end of application graph -->"),
}
RIG_PACKAGES = ("rigs.cart", "rigs.ball_beam", "rigs.rolling_wheel")


def node(module: str) -> str:
    """The graph node a module belongs to."""
    parts = module.split(".")
    if parts[0] == "labd":
        if len(parts) == 1 or parts[1] in ("cli", "cli_common", "commands"):
            return "labd.cli"
        return ".".join(parts[:2])
    if parts[0] == "rigs":
        for pkg in RIG_PACKAGES:
            if module == pkg or module.startswith(pkg + "."):
                return pkg
    return parts[0]


def edges() -> set[tuple[str, str]]:
    """(importer, imported) node pairs, measured on the installed or checked-out code."""
    graph = grimp.build_graph(*ROOTS)
    out: set[tuple[str, str]] = set()
    for module in graph.modules:
        src = node(module)
        for imported in graph.find_modules_directly_imported_by(module):
            dst = node(imported)
            if dst != src and dst != "labd.core":
                out.add((src, dst))
    return out


def is_application(name: str) -> bool:
    return name.startswith("labd.") and name != "labd.core"


def graphs() -> dict[str, set[tuple[str, str]]]:
    """The lower layers' edges, and the application's among its own modules."""
    pairs = edges()
    lower = {(a, b) for a, b in pairs if not is_application(a) and not is_application(b)}
    app = {(a, b) for a, b in pairs if is_application(a) and is_application(b)}
    return {"lower": lower, "application": app}


def mermaid(pairs: set[tuple[str, str]]) -> str:
    ids = {name: name.replace(".", "_") for pair in pairs for name in pair}
    lines = ["```mermaid", "flowchart TD"]
    lines += [f"    {ids[a]}[{a}] --> {ids[b]}[{b}]" for a, b in sorted(pairs)]
    lines.append("```")
    return "\n".join(lines)


def drawn(text: str, which: str) -> str:
    """A graph block as the document has it."""
    begin, end = MARKERS[which]
    return text[text.index(begin) + len(begin) : text.index(end)].strip()


def main(argv: list[str]) -> int:
    blocks = {which: mermaid(pairs) for which, pairs in graphs().items()}
    text = DOC.read_text(encoding="utf-8")
    if "--check" in argv:
        stale = [which for which, block in blocks.items() if drawn(text, which) != block]
        if stale:
            which = " and ".join(stale)
            print(f"docs/architecture.md: the {which} graph differs from the code's (make architecture)")
            return 1
        return 0
    if "--write" in argv:
        for which, block in blocks.items():
            begin, end = MARKERS[which]
            start, stop = text.index(begin) + len(begin), text.index(end)
            text = text[:start] + "\n" + block + "\n" + text[stop:]
        DOC.write_text(text, encoding="utf-8")
        return 0
    print("\n\n".join(blocks.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
