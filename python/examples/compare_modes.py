"""Feedforward against feedback on the small well, 20 seeds each: IoU per seed, mean ± sd,
and (if matplotlib is installed) a plot of IoU against seed.

    python python/examples/compare_modes.py [--seeds 20] [--scenario small_well] [--png iou.png]

Runs go on a thread pool: `rats.run` releases the GIL while the engine works.
"""

import argparse
import os
import statistics
from concurrent.futures import ThreadPoolExecutor

import rats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="small_well")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--png", default="compare_modes.png")
    a = ap.parse_args()

    scenario = rats.load_scenario(a.scenario)
    seeds = list(range(1, a.seeds + 1))
    modes = ["feedforward", "feedback"]
    jobs = [(m, s) for m in modes for s in seeds]
    with ThreadPoolExecutor(a.threads) as pool:
        results = list(pool.map(lambda job: rats.run(scenario, seed=job[1], mode=job[0], backend="cpu"), jobs))
    iou = {m: [r.metrics["iou"] for (mm, _), r in zip(jobs, results) if mm == m] for m in modes}
    for m in modes:
        v = iou[m]
        print(f"{m:12s} IoU {statistics.mean(v):.3f} ± {statistics.stdev(v):.3f} over {len(v)} seeds")

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib not installed: no plot)")
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    for m in modes:
        ax.plot(seeds, iou[m], "o-", label=f"{m} (mean {statistics.mean(iou[m]):.3f})")
    ax.set_xlabel("seed")
    ax.set_ylabel("IoU")
    ax.set_title(f"{scenario.name}: feedforward vs feedback, {len(seeds)} seeds")
    ax.legend()
    fig.tight_layout()
    fig.savefig(a.png, dpi=120)
    print(f"wrote {a.png}")


if __name__ == "__main__":
    main()
