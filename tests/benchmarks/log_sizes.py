"""The largest message of each topic of a flight log, and what replay's reader holds of it: the figures the
log reader's caps are set against (flight/log/reader.py; docs/BENCHMARKS.md, "Log message sizes").

    .venv/bin/dualtrack fly missions/five_obstacles.yaml --fdm simple --out runs/logsizes
    .venv/bin/python tests/benchmarks/log_sizes.py runs/logsizes/flight.mcap

Prints, per topic: messages, the largest message in bytes, the most containers ('{' and '[') and values in
one message (as the reader counts them, before decoding), and the bytes per second of flight.
"""

from __future__ import annotations

import sys
from collections import defaultdict

from mcap.reader import make_reader

from flight.log.reader import json_shape


def main(path: str) -> None:
    count: dict[str, int] = defaultdict(int)
    largest: dict[str, int] = defaultdict(int)
    containers: dict[str, int] = defaultdict(int)
    values: dict[str, int] = defaultdict(int)
    total: dict[str, int] = defaultdict(int)
    first_ns = last_ns = None
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            topic = channel.topic
            count[topic] += 1
            total[topic] += len(message.data)
            largest[topic] = max(largest[topic], len(message.data))
            c, v = json_shape(message.data)
            containers[topic] = max(containers[topic], c)
            values[topic] = max(values[topic], v)
            first_ns = message.log_time if first_ns is None else min(first_ns, message.log_time)
            last_ns = message.log_time if last_ns is None else max(last_ns, message.log_time)
    span_s = max((last_ns - first_ns) / 1e9, 1e-9) if first_ns is not None else float("nan")
    print(f"{path}: {span_s:.1f} s of messages\n")
    print("| topic | messages | largest, bytes | most containers | most values | bytes/s |")
    print("| --- | --- | --- | --- | --- | --- |")
    for topic in sorted(count, key=lambda t: -largest[t]):
        print(
            f"| {topic} | {count[topic]:,} | {largest[topic]:,} | {containers[topic]:,} | {values[topic]:,} "
            f"| {total[topic] / span_s:,.0f} |"
        )


if __name__ == "__main__":
    main(sys.argv[1])
