"""Two revisions of jaxsparse side by side: the same `jaxsparse` command in each, alternating, as JSON.

    python tools/compare_revisions.py --rev old=main~3 --rev new=HEAD --rounds 3 -- \\
        bench attention --tokens 8352 --sparsity 0.5,0.75,0.9 --backend gather --json

Each `--rev NAME=GIT_REV` is exported from this checkout (`git archive`) into a temporary folder laid out
as the installed package (`kernels/` and `convert/` inside `jaxsparse/`), and the command after `--` runs as
`python -m jaxsparse.cli ...` with that folder first on `PYTHONPATH`, in a fresh process per run. Runs
alternate between the revisions round by round (these machines are noisy: compare medians of runs made
in one sitting). The command must print a JSON array of records (`--json`); records are matched across
revisions by their position, and for every numeric field named by `--fields` the medians per revision and
the ratio of each revision's median to the first revision's are printed as one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def export_revision(rev: str, into: Path) -> Path:
    """`rev` of this repository as an importable tree under `into` (returns the folder to put on PYTHONPATH)."""
    into.mkdir(parents=True, exist_ok=True)
    archive = into / "source.tar"
    with archive.open("wb") as handle:
        subprocess.run(["git", "-C", str(REPO), "archive", rev], stdout=handle, check=True)
    tree = into / "tree"
    with tarfile.open(archive) as tar:
        tar.extractall(tree, filter="data")
    src = into / "src"
    shutil.copytree(tree / "jaxsparse", src / "jaxsparse")
    for mapped in ("kernels", "convert"):  # pyproject's package-dir: jaxsparse.kernels, jaxsparse.convert
        shutil.copytree(tree / mapped, src / "jaxsparse" / mapped)
    return src


def run(src: Path, command: list[str]) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(src) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run([sys.executable, "-m", "jaxsparse.cli", *command], env=env, cwd=src.parent,
                          capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"compare_revisions: {' '.join(command)} failed in {src}:\n{done.stderr[-4000:]}")
    start = done.stdout.index("[")
    return json.loads(done.stdout[start:])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        raise SystemExit("compare_revisions: give the jaxsparse command after --")
    split = argv.index("--")
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rev", action="append", required=True, help="NAME=GIT_REV (two or more)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--fields", default="seconds,compile_seconds",
                        help="comma list of the numeric record fields to compare")
    args = parser.parse_args(argv[:split])
    command = argv[split + 1:]
    revisions = [tuple(item.split("=", 1)) for item in args.rev]
    if len(revisions) < 2 or any(len(r) != 2 for r in revisions):
        raise SystemExit("compare_revisions: give at least two --rev NAME=GIT_REV")
    fields = [f for f in args.fields.split(",") if f]
    with tempfile.TemporaryDirectory() as scratch:
        trees = {name: export_revision(rev, Path(scratch) / name) for name, rev in revisions}
        runs: dict[str, list[list[dict]]] = {name: [] for name in trees}
        for round_index in range(args.rounds):
            order = list(trees) if round_index % 2 == 0 else list(reversed(trees))
            for name in order:
                runs[name].append(run(trees[name], command))
                print(f"[compare_revisions] round {round_index + 1}: {name} done", file=sys.stderr)
    first = revisions[0][0]
    table = []
    for position, record in enumerate(runs[first][0]):
        row = {"record": {k: v for k, v in record.items() if not isinstance(v, float | dict | list)}}
        for field in fields:
            medians = {}
            for name in trees:
                values = [r[position].get(field) for r in runs[name] if isinstance(r[position].get(field), int | float)]
                medians[name] = statistics.median(values) if values else None
            row[field] = {"median": medians, "runs": {n: [r[position].get(field) for r in runs[n]] for n in trees},
                          "ratio_to_" + first: {n: (m / medians[first] if m is not None and medians[first] else None)
                                                for n, m in medians.items()}}
        table.append(row)
    json.dump({"command": command, "revisions": dict(revisions), "rounds": args.rounds, "records": table},
              sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
