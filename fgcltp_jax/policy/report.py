"""The policy study's report: the paper's Table IV layout with intervals, paired tests and the room touch has.

Per (task, arm) the evaluation stage stores, per training seed, every held-out episode's success (the
same evaluation seeds for every arm). From those:

* pooled success over all (training seed, episode) pairs, with its 95 % Wilson interval;
* mean +- std of the per-seed success rates (the spread over training seeds);
* McNemar's exact test against 3D-TLA, paired by (training seed, episode): b = episodes only the arm
  solved, c = episodes only 3D-TLA solved, p = min(1, 2 P[Bin(b + c, 1/2) <= min(b, c)]);
* the paper's protocol-sized view: the first 20 evaluation seeds of training seed 0, as k / 20;
* whether 3D-TLA beats an arm with the two intervals apart.
"""

from __future__ import annotations

import math

import numpy as np

from fgcltp_jax.envs.evaluate import wilson_interval

PAPER_TABLE_IV = {
    "insert_tube": {"act": 70.0, "dp": 75.0, "tla": 85.0},
    "wipe_board": {"act": 65.0, "dp": 65.0, "tla": 75.0},
    "handwriting": {"act": 45.0, "dp": 50.0, "tla": 60.0},
}
LABELS = {
    "act": "ACT", "dp": "DP", "tla": "3D-TLA", "dp_t": "DP+T", "act_t": "ACT+T", "expert": "expert",
    "blind": "blind expert", "tla_no_touch": "3D-TLA w/o touch", "tla_cltp": "3D-TLA, CLTP encoder",
    "tla_notoken": "3D-TLA, FG-CLTP w/o token encoder", "tla_random": "3D-TLA, random frozen encoder",
    "tla_stage1_only": "3D-TLA, stage 1 only", "tla_no_stage1": "3D-TLA, no stage 1", "tla_multitask": "3D-TLA, multi-task",
}
TABLE_ORDER = ("act", "dp", "tla", "dp_t", "act_t", "expert", "blind")
TRIALS = 20


def mcnemar_exact(a: np.ndarray, b: np.ndarray) -> dict:
    """Exact two-sided McNemar test of paired successes ``a`` and ``b`` (same shape, bool)."""
    a, b = np.asarray(a, bool).ravel(), np.asarray(b, bool).ravel()
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes must have one shape, got {a.shape} and {b.shape}")
    only_a, only_b = int((a & ~b).sum()), int((~a & b).sum())
    n, k = only_a + only_b, min(only_a, only_b)
    p = 1.0 if n == 0 else min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)
    return {"only_first": only_a, "only_second": only_b, "p": p}


def summarize(result: dict) -> dict:
    """Pooled figures of one arm's evaluation stage ``{"seeds": [...], "success": [[...] per seed], ...}``."""
    success = np.asarray(result["success"], bool)  # (S, episodes)
    lo, hi = wilson_interval(int(success.sum()), int(success.size))
    rates = success.mean(axis=1)
    first = success[0, :TRIALS]
    return {
        "pooled": float(success.mean()), "wilson_95": [lo, hi], "episodes": int(success.size),
        "seed_mean": float(rates.mean()), "seed_std": float(rates.std(ddof=1)) if len(rates) > 1 else 0.0,
        "per_seed": rates.tolist(), "trials_20": f"{int(first.sum())}/{first.size}",
        "unstable": int(np.asarray(result.get("unstable", np.zeros_like(success)), bool).sum()),
        "flagged": int(np.asarray(result.get("flagged", np.zeros_like(success)), bool).sum()),
        "metrics": result.get("metrics", {}),
    }


def compare(results: dict[str, dict], reference: str = "tla") -> dict[str, dict]:
    """``{arm: McNemar vs reference, and whether the reference is ahead with intervals apart}``, paired
    over the training seeds both arms have."""
    if reference not in results:
        return {}
    ref = results[reference]
    out = {}
    for arm, result in results.items():
        if arm == reference:
            continue
        seeds = [s for s in result["seeds"] if s in ref["seeds"]]
        if arm in ("expert", "blind"):  # one run, paired with every training seed of the reference
            a = np.broadcast_to(np.asarray(result["success"], bool)[:1], np.asarray(ref["success"]).shape)
            b = np.asarray(ref["success"], bool)
        elif seeds:
            a = np.asarray([result["success"][result["seeds"].index(s)] for s in seeds], bool)
            b = np.asarray([ref["success"][ref["seeds"].index(s)] for s in seeds], bool)
        else:
            continue
        if a.shape != b.shape:
            continue
        test = mcnemar_exact(a, b)
        s_arm, s_ref = summarize(result), summarize(ref)
        test["reference_ahead_intervals_apart"] = s_ref["wilson_95"][0] > s_arm["wilson_95"][1]
        out[arm] = test
    return out


def cell(s: dict) -> str:
    lo, hi = s["wilson_95"]
    spread = f", {100 * s['seed_mean']:.1f} +- {100 * s['seed_std']:.1f}" if len(s["per_seed"]) > 1 else ""
    return f"{100 * s['pooled']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]{spread}"


def table_iv(results: dict[str, dict[str, dict]]) -> str:
    """Markdown: the paper's Table IV layout (task x arm), each cell pooled % [Wilson 95 %], mean +- std
    over training seeds; then per task the paired tests against 3D-TLA."""
    arms = [a for a in TABLE_ORDER if any(a in r for r in results.values())]
    lines = ["| task | " + " | ".join(LABELS[a] for a in arms) + " | paper ACT / DP / 3D-TLA |",
             "|---|" + "---|" * (len(arms) + 1)]
    for task, arm_results in results.items():
        cells = [cell(summarize(arm_results[a])) if a in arm_results else "" for a in arms]
        paper = PAPER_TABLE_IV.get(task, {})
        lines.append(f"| {task} | " + " | ".join(cells) + f" | {paper.get('act', '')} / {paper.get('dp', '')} / {paper.get('tla', '')} |")
    lines += ["", "Against 3D-TLA, paired by (training seed, episode): McNemar exact p (episodes only the arm / only 3D-TLA solved),",
              "3D-TLA ahead with intervals apart; the first 20 evaluation seeds of training seed 0; unstable and flagged episodes.", "",
              "| task | arm | p | only arm / only 3D-TLA | 3D-TLA ahead, apart | 20 trials | unstable | flagged |",
              "|---|---|---|---|---|---|---|---|"]
    for task, arm_results in results.items():
        tests = compare(arm_results)
        for arm in [a for a in arm_results if a != "tla"] + (["tla"] if "tla" in arm_results else []):
            s = summarize(arm_results[arm])
            t = tests.get(arm)
            test = f"{t['p']:.3g} | {t['only_first']} / {t['only_second']} | {'yes' if t['reference_ahead_intervals_apart'] else 'no'}" if t else "| |"
            lines.append(f"| {task} | {LABELS.get(arm, arm)} | {test} | {s['trials_20']} | {s['unstable']} | {s['flagged']} |")
    return "\n".join(lines)


def verdict(results: dict[str, dict[str, dict]]) -> dict:
    """Whether 3D-TLA beats both baselines (DP, ACT) on every task with intervals apart, and whether it
    beats each of its ablations (touch removed or swapped, one training stage; intervals apart), where
    those arms ran."""
    beats, ablations = {}, {}
    for task, arms in results.items():
        tests = compare(arms)
        beats[task] = {arm: tests[arm]["reference_ahead_intervals_apart"] for arm in ("dp", "act") if arm in tests}
        ablations[task] = {arm: t["reference_ahead_intervals_apart"] for arm, t in tests.items() if arm.startswith("tla_")}
    complete = all(len(v) == 2 for v in beats.values()) and bool(beats)
    return {"beats_baselines": beats, "beats_both_on_every_task": complete and all(all(v.values()) for v in beats.values()),
            "beats_ablations": {t: v for t, v in ablations.items() if v}}


__all__ = ["PAPER_TABLE_IV", "LABELS", "mcnemar_exact", "summarize", "cell", "compare", "table_iv", "verdict"]
