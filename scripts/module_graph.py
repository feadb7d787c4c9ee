#!/usr/bin/env python3
"""The module picture of each crate: which of its modules use which (`use crate::x`,
`crate::x::` paths, `super::` from a folder module's children), printed as a list; with
--check, exit 1 if any crate's modules form an import cycle.

    python3 scripts/module_graph.py            # print the graph of every crate
    python3 scripts/module_graph.py --check    # also fail on a cycle (scripts/test.sh)

A folder module (`engine/mod.rs` and its children) counts as one node of its crate, so a child
using its parent's types is not a cycle; inside it, its children are nodes of their own.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CRATES = ["planner", "server", "client", "proto"]
CRATE_PATH = re.compile(r"\bcrate::(\w+)")
USE_GROUP = re.compile(r"\buse\s+crate::\{([^;]*)\}", re.S)
SUPER_PATH = re.compile(r"\bsuper::(\w+)")


def strip_tests(text: str) -> str:
    """Drops `#[cfg(test)] mod tests { ... }` (tests may use anything)."""
    out, i = [], 0
    for m in re.finditer(r"#\[cfg\(test\)\]\s*(pub(\(\w+\))?\s+)?mod\s+\w+\s*\{", text):
        if m.start() < i:
            continue
        out.append(text[i:m.start()])
        depth, j = 1, m.end()
        while depth and j < len(text):
            depth += {"{": 1, "}": -1}.get(text[j], 0)
            j += 1
        i = j
    out.append(text[i:])
    return "".join(out)


def strip_comments(text: str) -> str:
    return re.sub(r"//[^\n]*", "", text)


def uses(text: str) -> set[str]:
    text = strip_comments(strip_tests(text))
    names = set(CRATE_PATH.findall(text))
    for group in USE_GROUP.findall(text):
        names |= {g.strip().split("::")[0] for g in group.split(",") if g.strip()}
    return names


def graph(src: Path) -> dict[str, set[str]]:
    """Top-level module -> the top-level modules it uses (and, for folder modules, the graph of
    their children under `folder/child`)."""
    nodes: dict[str, set[str]] = {}
    for f in sorted(src.rglob("*.rs")):
        rel = f.relative_to(src)
        if rel.parts[0] == "bin" or rel.name in ("main.rs",):
            continue
        top = rel.parts[0].removesuffix(".rs")
        if top == "lib":
            continue
        text = f.read_text()
        nodes.setdefault(top, set()).update(uses(text) - {top})
        if len(rel.parts) > 1 and rel.name != "mod.rs":
            child = f"{top}/{rel.stem}"
            siblings = set(SUPER_PATH.findall(strip_comments(strip_tests(text))))
            nodes.setdefault(child, set()).update(
                f"{top}/{s}" for s in siblings if (src / top / f"{s}.rs").exists()
            )
    known = set(nodes)
    return {n: {u for u in deps if u in known} for n, deps in nodes.items()}


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    found, state, stack = [], {}, []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(g.get(n, ())):
            if state.get(m) == 1:
                found.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(g):
        if n not in state:
            visit(n)
    return found


def main() -> int:
    check = "--check" in sys.argv[1:]
    bad = 0
    for crate in CRATES:
        src = ROOT / crate / "src"
        if not src.is_dir():
            continue
        g = graph(src)
        print(f"{crate}:")
        for n in sorted(g):
            print(f"  {n:28} -> {', '.join(sorted(g[n])) or '-'}")
        for c in cycles(g):
            bad += 1
            print(f"  CYCLE: {' -> '.join(c)}")
    if check:
        print(f"module_graph: {bad} cycle(s)")
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
