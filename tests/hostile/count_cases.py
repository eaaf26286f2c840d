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


def table(nodes: list[str]) -> str:
    counts: Counter = Counter()
    for node in nodes:
        m = ID.search(node)
        if m:
            counts[(m.group(1), m.group(2))] += 1
        else:
            counts[(Path(node.split("::")[0]).stem.removeprefix("test_"), "other")] += 1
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
