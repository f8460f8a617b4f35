"""``cert-mppi bench koopman``: EDMD fit time / peak memory, and SDP, exact-gamma* and numpy-check times.

Systems for the certificate timings are seeded random ones: ``A`` Gaussian rescaled to spectral radius
``--rho``, ``E`` Gaussian (N, 2). Goals (issue 3): exact gamma* at N=35 < 50 ms, numpy re-verification
< 1 ms, SDP at N=70 < 5 s. BLAS threads follow OMP_NUM_THREADS / OPENBLAS_NUM_THREADS (set them to 1 for
the single-core numbers the monitor sees).
"""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "koopman",
        help="Koopman EDMD fit time and memory; SDP / exact gamma* / numpy check times for N in --sizes",
        description="With --data, streams the dataset through the EDMD fit (polynomial degree 3) and reports wall "
        "time, snapshot pairs and peak memory (tracemalloc peak of Python/numpy allocations and the process's max "
        "RSS). Then times the certificate computations on seeded random systems of each size.",
    )
    parser.add_argument("--data", help="dataset to fit (e.g. the paper-scale set: 8000 x 30 s)")
    parser.add_argument("--dictionary", choices=("polynomial", "sindy-rbf"), default="polynomial")
    parser.add_argument("--sizes", type=int, nargs="*", default=[10, 35, 70])
    parser.add_argument("--rho", type=float, default=0.95, help="spectral radius of the random A (0.95)")
    parser.add_argument("--inputs", type=int, default=2, help="columns of E (2)")
    parser.add_argument("--repeat", type=int, default=3, help="repeats of the SDP and exact timings (3)")
    parser.add_argument(
        "--primal-max", type=int, default=10, help="also time the primal SDP up to this N (10)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.set_defaults(func=run)


def _median_time(fn, repeat: int) -> tuple[float, Any]:
    import statistics
    import time

    times, out = [], None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def run(args: argparse.Namespace) -> int:
    import json
    import os
    import resource
    import time
    import tracemalloc

    import numpy as np

    from ..certify.hinf import exact_gain
    from ..certify.lmi import verify_lmi
    from ..certify.sdp import solve_iss_sdp

    results: dict = {
        "blas_threads": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")},
        "cpu_count": os.cpu_count(),
    }
    if args.data:
        from ..koopman.training import KoopmanConfig, KoopmanFitter

        tracemalloc.start()
        t0 = time.perf_counter()
        fitter = KoopmanFitter(args.data, KoopmanConfig(dictionary=args.dictionary), progress=False)
        t_acc = time.perf_counter() - t0
        t1 = time.perf_counter()
        model = fitter.fit()
        t_fit = time.perf_counter() - t1
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        results["fit"] = {
            "data": args.data,
            "pairs": fitter.train_moments_.count + fitter.test_moments_.count,
            "train_pairs": fitter.train_moments_.count,
            "lifted_dim": model.lifted_dim,
            "stream_and_accumulate_s": t_acc,
            "solve_s": t_fit,
            "tracemalloc_peak_mb": peak / 2**20,
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }
    rng = np.random.default_rng(args.seed)
    rows = []
    for n in args.sizes:
        a = rng.standard_normal((n, n))
        a *= args.rho / np.max(np.abs(np.linalg.eigvals(a)))
        e = rng.standard_normal((n, args.inputs))
        t_exact, gain = _median_time(lambda a=a, e=e: exact_gain(a, e), args.repeat)
        t_sdp, sdp = _median_time(lambda a=a, e=e: solve_iss_sdp(a, e), args.repeat)
        row = {
            "N": n,
            "exact_ms": 1e3 * t_exact,
            "exact_gamma": gain.gamma,
            "pencil_tests": gain.pencil_tests,
            "sdp_s": t_sdp,
            "sdp_formulation": sdp.formulation,
            "sdp_solver": sdp.solver,
            "sdp_status": sdp.status,
            "sdp_gamma": sdp.gamma,
            "relative_difference": (sdp.gamma - gain.gamma) / gain.gamma if sdp.gamma else None,
        }
        if sdp.P is not None:
            reps = 2000
            verify_lmi(sdp.P, a, e, sdp.gamma)
            t0 = time.perf_counter()
            for _ in range(reps):
                check = verify_lmi(sdp.P, a, e, sdp.gamma)
            row["verify_ms"] = 1e3 * (time.perf_counter() - t0) / reps
            row["verify_ok"] = check.ok
        if n <= args.primal_max:
            t_p, primal = _median_time(
                lambda a=a, e=e: solve_iss_sdp(a, e, formulation="primal"), args.repeat
            )
            row["primal_sdp_s"] = t_p
            row["primal_gamma"] = primal.gamma
        rows.append(row)
    results["certificates"] = rows
    if args.json:
        print(json.dumps(results, indent=1))
        return 0
    if "fit" in results:
        f = results["fit"]
        print(
            f"EDMD fit of {f['data']}: {f['pairs']:,} snapshot pairs, N={f['lifted_dim']}: stream+accumulate "
            f"{f['stream_and_accumulate_s']:.1f} s, solve {1e3 * f['solve_s']:.1f} ms, tracemalloc peak "
            f"{f['tracemalloc_peak_mb']:.0f} MiB, max RSS {f['max_rss_mb']:.0f} MiB"
        )
    print(
        f"BLAS threads: {results['blas_threads']}; random systems rho={args.rho}, p={args.inputs}, seed={args.seed}"
    )
    print(
        f"{'N':>4} {'exact ms':>9} {'tests':>5} {'SDP s':>7} {'formulation':>13} {'verify ms':>9} {'rel diff':>9} {'primal s':>9}"
    )
    for r in rows:
        primal = f"{r['primal_sdp_s']:.2f}" if "primal_sdp_s" in r else "-"
        rel = f"{r['relative_difference']:.1e}" if r["relative_difference"] is not None else "-"
        print(
            f"{r['N']:>4} {r['exact_ms']:>9.2f} {r['pencil_tests']:>5} {r['sdp_s']:>7.2f} {r['sdp_formulation']:>13} "
            f"{r.get('verify_ms', float('nan')):>9.3f} {rel:>9} {primal:>9}"
        )
    return 0
