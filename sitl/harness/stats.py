"""The statistics of the bench and of the acceptance run on generated worlds: rates with their 95 % Wilson
intervals, paired runs of two agents and the exact one-sided McNemar test, the summary of a list of runs."""

from __future__ import annotations

import math

import numpy as np


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95 % Wilson score interval of a rate (lower, upper)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def mcnemar_one_sided(wins: int, losses: int) -> float:
    """The exact one-sided McNemar test of paired runs (the same worlds and seeds flown by two agents):
    wins, the pairs agent A succeeded and agent B failed; losses, the reverse. Returns the p-value of
    "A succeeds no more often than B", P(X >= wins) for X ~ Binomial(wins + losses, 1/2): small when A
    is ahead by more than chance. Pairs both agents succeeded or both failed tell nothing about which
    is ahead, and do not count. 1.0 when there is no discordant pair."""
    if wins < 0 or losses < 0:
        raise ValueError(f"mcnemar_one_sided: counts must be >= 0, got {wins}, {losses}")
    n = wins + losses
    return sum(math.comb(n, k) for k in range(wins, n + 1)) / 2**n


def paired_successes(runs_a: list[dict], runs_b: list[dict]) -> tuple[int, int, int]:
    """(pairs, wins, losses) of two agents' runs matched by (mission, seed): pairs, how many matched;
    wins, those A succeeded and B did not; losses, the reverse. Unmatched runs are left out."""
    b = {(r["mission"], r["seed"]): bool(r["success"]) for r in runs_b}
    pairs = wins = losses = 0
    for r in runs_a:
        key = (r["mission"], r["seed"])
        if key not in b:
            continue
        pairs += 1
        wins += bool(r["success"]) and not b[key]
        losses += b[key] and not bool(r["success"])
    return pairs, wins, losses


def summarize(runs: list[dict]) -> dict:
    """Rates and means of a list of run records (metrics plus end_reason)."""
    n = len(runs)
    succ = sum(r["success"] for r in runs)
    coll = sum(r["collided"] for r in runs)
    stuck = sum(r["end_reason"] == "timeout" for r in runs)
    ok = [r for r in runs if r["success"]]
    p50 = [r["step_ms_p50"] for r in runs if r["step_ms_p50"] is not None]
    p99 = [r["step_ms_p99"] for r in runs if r["step_ms_p99"] is not None]
    return {
        "runs": n,
        "success": succ / n if n else math.nan,
        "success_ci95": wilson(succ, n),
        "collided": coll / n if n else math.nan,
        "collided_ci95": wilson(coll, n),
        "stuck": stuck / n if n else math.nan,
        "M_dev_m": float(np.mean([r["M_dev_m"] for r in ok])) if ok else math.nan,
        "T_exec_s": float(np.mean([r["T_exec_s"] for r in ok])) if ok else math.nan,
        "switches": float(np.mean([r["switches"] for r in runs])) if runs else math.nan,
        "step_ms_p50": float(np.median(p50)) if p50 else math.nan,
        "step_ms_p99": float(np.median(p99)) if p99 else math.nan,
        "step_ms_p99_worst": float(np.max(p99)) if p99 else math.nan,
    }
