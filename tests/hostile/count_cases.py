"""Table the hostile suite's cases by command and by class, from their ids.

    python tests/hostile/count_cases.py          # markdown table on stdout

A case id reads `command.class.detail` (see conftest.py); a case whose id does not is counted
under its file's name, class `other`.
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

HERE = Path(__file__).resolve().parent
ID = re.compile(r"\[([a-z]+)\.([a-z0-9-]+)\.[^\]]*\]$")


def collect() -> list[str]:
    out = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q",
                          "-p", "no:cacheprovider", str(HERE)], capture_output=True, text=True,
                         cwd=HERE.parents[1])
    return [ln for ln in out.stdout.splitlines() if "::" in ln]


# files whose cases are named by behaviour: their class, and the command read off the case
FILE_CLASS = {"test_bounds.py": "bounds", "test_manifest.py": "manifest",
              "test_pack_damage.py": "damage"}
COMMANDS = ("build", "query", "run", "simulate", "flight", "demo", "eval", "info", "verify")


def _classify(node: str) -> tuple[str, str]:
    path, name = node.split("::", 1)
    cls = FILE_CLASS.get(Path(path).name, "other")
    param = name[name.index("[") + 1:] if "[" in name else ""
    words = re.findall(r"[a-z]+", param.lower()) + re.findall(r"[a-z]+", name.split("[")[0])
    command = next((w for w in words if w in COMMANDS), None)
    if command is None:
        command = "run" if "live_run" in name else "library"
    return command, cls


def table(nodes: list[str]) -> str:
    counts: Counter = Counter()
    for node in nodes:
        m = ID.search(node)
        if m:
            counts[(m.group(1), m.group(2))] += 1
        else:
            counts[_classify(node)] += 1
    commands = sorted({c for c, _ in counts})
    classes = sorted({k for _, k in counts})
    lines = ["| command | " + " | ".join(classes) + " | total |",
             "|---" * (len(classes) + 2) + "|"]
    for c in commands:
        row = [counts[(c, k)] for k in classes]
        lines.append(f"| {c} | " + " | ".join(str(v) if v else "" for v in row)
                     + f" | {sum(row)} |")
    col = [sum(counts[(c, k)] for c in commands) for k in classes]
    lines.append("| **total** | " + " | ".join(map(str, col)) + f" | **{sum(col)}** |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(collect()))
