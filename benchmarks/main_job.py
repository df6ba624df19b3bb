"""
The README's main job as a newcomer runs it, measured: ``python -m sb3_dpc.run --env Hopper --algo sac-dpc --preset
cpu`` (its default threads: the machine's cores), timed from start to end, with the deployed return at every
evaluation and the run's own timing split; written as one JSON file.

    python benchmarks/main_job.py --out results/policy/main_job_20k_current.json

Run it with nothing else on the machine: the README states the wall clock it measures.
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sb3_dpc.utils import atomic_write_json

MAIN_JOB = ["--env", "Hopper", "--algo", "sac-dpc", "--preset", "cpu"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="the JSON file to write")
    parser.add_argument(
        "--machine",
        default="2-core CPU, the run's default --threads (2), nothing else running",
        help="what ran beside it, in words (the CPU, cores and threads are in the run's timing: timing.machine)",
    )
    parser.add_argument("--log-folder", default=None, help="where the run folder goes (default: a temporary folder)")
    args = parser.parse_args()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        log_folder = Path(args.log_folder or tmp)
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "sb3_dpc.run", *MAIN_JOB, "-f", str(log_folder)], check=True)
        wall = time.perf_counter() - start
        (run,) = sorted((log_folder / "sac-dpc").glob("ConfoundedHopper-v0_*"))[-1:]
        evaluations = np.load(run / "evaluations.npz")
        payload = {
            "command": "python -m sb3_dpc.run " + " ".join(MAIN_JOB),
            "code": f"commit {commit or 'unknown'}",
            "machine": args.machine,
            "wall_seconds_start_to_end": round(wall, 1),
            "timesteps": [int(step) for step in evaluations["timesteps"]],
            "deployed_return_mean": [float(value) for value in evaluations["results"].mean(axis=1)],
            "deployed_return_std": [float(value) for value in evaluations["results"].std(axis=1)],
            "episode_length_mean": [float(value) for value in evaluations["ep_lengths"].mean(axis=1)],
            "timing": json.loads((run / "timing.json").read_text()),
        }
    atomic_write_json(args.out, payload)
    print(f"{payload['wall_seconds_start_to_end'] / 60:.1f} minutes; deployed return {payload['deployed_return_mean']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
