#!/usr/bin/env python3
"""Size of the workspace's Rust code, tests left out: per crate the largest file (lines)
and the largest function (lines from `fn` to its closing brace), and every function of
80 lines or more. Run from the repository root: `python3 .ci/code-stats.py`."""
import pathlib
import re
import sys

CRATES = ["server", "tiles", "cache", "model", "synth", "trainer"]
FN = re.compile(r"^\s*(pub(\([^)]*\))?\s+)?(const\s+)?(async\s+)?(unsafe\s+)?fn\s+(\w+)")


def strip(line):
    """The line without string literals and `//` comments (enough for brace counting)."""
    line = re.sub(r'r#*"[^"]*"#*', '""', line)
    line = re.sub(r'"(\\.|[^"\\])*"', '""', line)
    line = re.sub(r"'(\\.|[^'\\])'", "''", line)
    return line.split("//", 1)[0]


def production_lines(path):
    """The file's lines up to its `#[cfg(test)]` module (unit tests sit at the end)."""
    lines = path.read_text().splitlines()
    for i, l in enumerate(lines):
        if l.startswith("#[cfg(test)]") and i + 1 < len(lines) and lines[i + 1].startswith("mod "):
            return lines[:i]
    return lines


def functions(lines):
    """(name, first line, length) of every function with a body."""
    out = []
    for i, l in enumerate(lines):
        m = FN.match(l)
        if not m:
            continue
        depth, opened = 0, False
        for j in range(i, len(lines)):
            s = strip(lines[j])
            if not opened and ";" in s and "{" not in s:
                break  # a declaration without a body
            depth += s.count("{") - s.count("}")
            opened = opened or "{" in s
            if opened and depth <= 0:
                out.append((m.group(6), i + 1, j - i + 1))
                break
    return out


def main():
    long_fns = []
    print("| crate | largest file (lines) | largest function (lines) |")
    print("|---|---|---|")
    for crate in CRATES:
        files = [p for p in pathlib.Path(crate, "src").rglob("*.rs") if p.name != "tests.rs"]
        sizes = [(len(production_lines(p)), str(p)) for p in files]
        fns = [(n, str(p), line, length) for p in files for (n, line, length) in functions(production_lines(p))]
        big = max(sizes)
        top = max(fns, key=lambda f: f[3])
        print(f"| {crate} | {big[1]} ({big[0]}) | {top[1]}:{top[2]} `{top[0]}` ({top[3]}) |")
        long_fns += [f for f in fns if f[3] >= 80]
    print(f"\n{len(long_fns)} functions of 80 lines or more:")
    for n, p, line, length in sorted(long_fns, key=lambda f: -f[3]):
        print(f"  {length:4d}  {p}:{line} {n}")


if __name__ == "__main__":
    sys.exit(main())
