"""What the sector memory did in the flights of a `soak.py --matrix loss` run: per cell, the scans whole
and partial (the flight process's cloud-stream line), the share of Brain steps that had at least one
unknown sector (nothing seen there within SectorConfig.max_age_s: the guard braked towards it), and the
most unknown sectors in one step. Not a test:

    .venv/bin/python tests/benchmarks/loss_sectors.py runs/soak/loss
"""

from __future__ import annotations

import json
import re
import sys
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from flight.log.reader import read_log  # noqa: E402


def main() -> int:
    out = Path(sys.argv[1])
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    cells: dict[str, dict] = defaultdict(lambda: defaultdict(int))
    order: list[str] = []
    for row in rows:
        cell = cells[row["cell"]]
        if row["cell"] not in order:
            order.append(row["cell"])
        m = re.search(r"(\d+) scans \((\d+) whole, (\d+) with (\d+) sectors missing", row["cloud"])
        if m:
            cell["scans"] += int(m.group(1))
            cell["whole"] += int(m.group(2))
            cell["sectors_missing"] += int(m.group(4))
        decisions = read_log(Path(row["folder"]) / "flight.mcap", ["/brain/decision"]).topic("/brain/decision")
        steps = [d for d in decisions if d["acting"] != "transit"]
        cell["steps"] += len(steps)
        cell["unknown_steps"] += sum(1 for d in steps if d.get("sectors_unknown", 0) > 0)
        cell["unknown_max"] = max(cell["unknown_max"], max((d.get("sectors_unknown", 0) for d in steps), default=0))
    print("| cell | scans | whole | sectors missing per scan | steps with an unknown sector | most unknown in a step |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name in order:
        c = cells[name]
        per_scan = c["sectors_missing"] / max(c["scans"], 1)
        share = 100 * c["unknown_steps"] / max(c["steps"], 1)
        print(
            f"| {name} | {c['scans']} | {c['whole']} | {per_scan:.1f} of 72 | {c['unknown_steps']} of {c['steps']} "
            f"({share:.2f} %) | {c['unknown_max']} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
