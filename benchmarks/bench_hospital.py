"""The hospital case study's closed loop: wall time per simulated second of one scene
(`fscbf hospital run`'s setting) under the CBF-QP and the FS-CBF-QP, compilation apart.

On the AWS hospital map (`aws-hospital`, shipped with the package) from (0, -33) to
(-10, 18), its default route, with 20 humans. Reported per controller: `compile_s`,
`wall_s` (the whole rollout, compiled), `sim_s` (simulated), `wall_per_sim_s` and, as a
same-run ratio, the FS-CBF-QP's cost relative to the CBF-QP's (`fs_over_cbf`).
Real time needs `wall_per_sim_s < 1`.

    python benchmarks/bench_hospital.py [--humans 20] [--seed 0] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_compile import machine  # noqa: E402

from fscbf.studies import HospitalScenario, hospital  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--humans", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    sc = HospitalScenario.load().replace(
        humans={"count": args.humans}, map={"source": "aws-hospital"}
    )
    where = "AWS hospital, (0, -33) -> (-10, 18)"
    setup = hospital.build(sc, seed=args.seed)
    sim_s = setup.steps * setup.sc.dt
    results = []
    print(f"{where}: {args.humans} humans, {setup.steps} steps of {setup.sc.dt} s")
    for name in ("cbf-qp", "fs-cbf-qp"):
        m = hospital.batch(setup, hospital.controller(setup, name))
        t0 = time.perf_counter()
        run = eqx.filter_jit(hospital.one_run).lower(m, {}).compile()
        t1 = time.perf_counter()
        jax.block_until_ready(run(m, {}).x)
        t2 = time.perf_counter()
        results.append(
            {
                "name": name,
                "compile_s": t1 - t0,
                "wall_s": t2 - t1,
                "sim_s": sim_s,
                "wall_per_sim_s": (t2 - t1) / sim_s,
            }
        )
        print(
            f"  {name:10s} compile {t1 - t0:6.2f} s  run {t2 - t1:6.2f} s  "
            f"{(t2 - t1) / sim_s * 1e3:7.2f} ms per simulated s"
        )
    ratio = results[1]["wall_s"] / results[0]["wall_s"]
    print(f"  FS-CBF-QP / CBF-QP wall time: {ratio:.2f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {"machine": machine(), "scene": where, "results": results, "fs_over_cbf": ratio},
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
