"""The CLI's thread policy beside a busy core: the quickstart training with the default threads,
``--threads 1`` and ``--threads 2``, while another process keeps one core busy.

    python benchmarks/threads_beside_busy_core.py [--config configs/cacla.yaml]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def timed_train(config: str, threads: list[str], out: str) -> float:
    """Seconds of one ``safe-rl [threads] train CONFIG --quick`` (OMP_NUM_THREADS unset)."""
    env = {k: v for k, v in __import__("os").environ.items() if k != "OMP_NUM_THREADS"}
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "safe_rl.cli", *threads, "train", config, "--quick", "--out", out,
                    "--overwrite", "--no-progress", "--no-check"], check=True, capture_output=True, env=env, cwd=ROOT)
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/cacla.yaml")
    args = parser.parse_args(argv)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(1.0)
        with tempfile.TemporaryDirectory() as out:
            timed_train(args.config, [], out)  # warm the compile cache: every row then loads it alike
            for label, threads in (("default", []), ("--threads 1", ["--threads", "1"]),
                                   ("--threads 2", ["--threads", "2"])):
                print(f"safe-rl {label:<12} train {args.config} --quick beside a busy core: "
                      f"{timed_train(args.config, threads, out):.1f} s", flush=True)
    finally:
        busy.kill()


if __name__ == "__main__":
    main()
