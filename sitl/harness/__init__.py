"""The evaluation harness: the in-process episode, the bench, its report, world generation, the paper's worlds and
the metrics. It flies the decision core on the simulator; nothing below it imports it."""
