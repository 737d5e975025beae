"""Default ``dbmm-train`` runs on several seeds, at most ``--parallel`` at a time, then the table.

    python experiments/run_seeds.py --env bridge --seeds 0 1 2 3 4 --out runs/seeds
    python experiments/run_seeds.py --env railway --seeds 0 1 2 3 4 --parallel 1

Each seed runs ``nice -n 10 python -m dbmm_rl.training.train env=<env> seed=<s> loop.progress=false
hydra.run.dir=<out>/<env>_<s>`` (extra Hydra overrides after ``--``); finished run directories
(with a ``summary.json``) are not rerun. The table (experiments/seed_table.py) lists every seed.
"""
import argparse
import subprocess
import sys
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="bridge", choices=["bridge", "railway", "continuous"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--out", type=Path, default=Path("runs/seeds"))
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides (after --)")
    args = ap.parse_args()
    todo = [s for s in args.seeds if not (args.out / f"{args.env}_{s}" / "summary.json").exists()]
    running: list[subprocess.Popen] = []
    while todo or running:
        running = [p for p in running if p.poll() is None]
        while todo and len(running) < args.parallel:
            seed = todo.pop(0)
            run_dir = args.out / f"{args.env}_{seed}"
            run_dir.mkdir(parents=True, exist_ok=True)
            cmd = ["nice", "-n", "10", sys.executable, "-m", "dbmm_rl.training.train", f"env={args.env}", f"seed={seed}",
                   "loop.progress=false", f"hydra.run.dir={run_dir}", *args.overrides]
            print(" ".join(cmd), flush=True)
            running.append(subprocess.Popen(cmd, stdout=open(run_dir / "stdout.log", "w"), stderr=subprocess.STDOUT))
        time.sleep(5)
    table = Path(__file__).with_name("seed_table.py")
    subprocess.run([sys.executable, str(table), *[str(args.out / f"{args.env}_{s}") for s in args.seeds]], check=True)


if __name__ == "__main__":
    main()
