"""``make demo``: the whole story on one machine, through the calibration service.

1. starts a calibration service (``memscal serve``: a Zenoh peer on a free port of
   127.0.0.1, data in OUT/service-data) in its own process;
2. simulates a one-hour ``gkv10-bench`` drive (a GKV-10-class MEMS unit after factory bench
   calibration, beside a navigation-grade reference INS/GNSS) and writes it as a calibration
   log;
3. submits it as the test engineer's laptop would (``memscal submit``: checksummed chunked
   upload, validated by the service) for the unit's serial: a calibration job (the
   factor-graph smoother) in a worker process;
4. follows the job's progress publications (phase, fraction, partial estimate with sigma);
5. fetches the coefficients by serial number as the unit's onboard computer would
   (``memscal fetch --unit``);
6. submits a compare job on the stored log (``memscal compare-remote``: the smoother and the
   paper's Kalman filter, with the simulation's truth), prints the comparison and the
   free-inertial dS table, and writes the HTML report with plots.

Outputs in OUT: drive.mcap, truth.json, calibration.json (fetched), compare.json,
compare.html (+ PNG plots), summary.json, service-data/, service.log.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from memscal.coefficients import save_coefficients
from memscal.progress import Progress
from memscal.sim.drive import SimConfig, simulate
from memscal.units import DEG_H


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m memscal.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="demo-output", help="output folder")
    parser.add_argument("--duration", type=float, default=3600.0, help="driving time, s")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--profile", default="gkv10-bench")
    args = parser.parse_args(argv)

    from memscal.compare import format_table
    from memscal.compare.report import write_html
    from memscal.io.writer import write_log
    from memscal.jsonfile import write_text_atomic
    from memscal.service.client import Client
    from memscal.service.launch import ServiceProcess

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    svc = ServiceProcess(out / "service-data", instance="demo", log_path=out / "service.log")
    t0 = time.perf_counter()
    with svc:
        print(f"1. service 'demo' running (pid {svc.proc.pid}) on {svc.endpoint}, data in "
              f"{svc.data_dir}, log {svc.log_path} ({time.perf_counter() - t0:.1f} s)")

        sim = simulate(SimConfig(profile=args.profile, seed=args.seed, driving_s=args.duration),
                       progress=Progress("simulate"))
        log_path, truth_path = out / "drive.mcap", out / "truth.json"
        write_log(log_path, sim.log)
        save_coefficients(sim.truth, truth_path)
        serial = sim.log.metadata.unit_serial
        print(f"2. simulated a {args.duration / 60:.0f}-min {args.profile} drive of unit "
              f"{serial}: {log_path} ({log_path.stat().st_size / 1e6:.1f} MB), {truth_path}")

        with Client([svc.endpoint], timeout_s=120) as laptop:
            t1 = time.perf_counter()
            job = laptop.submit(log_path, serial, progress=Progress("upload"))
            sha = job["log_sha256"]
            print(f"3. uploaded and submitted in {time.perf_counter() - t1:.1f} s (validated "
                  f"by the service); job {job['id']} queued for unit {serial}")
            partials = []

            def on_update(doc):
                if doc.get("partial"):
                    partials.append(doc["partial"])

            final = _follow(laptop, job, on_update)
            last = partials[-1]
            print(f"4. job done in {final['finished_s'] - final['started_s']:.1f} s; "
                  f"{len(partials)} partial estimates published while streaming, the last "
                  f"at t = {last['time_s']:.0f} s: gyro bias z "
                  f"{last['calibration'][2] / DEG_H:+.4f} ± {last['sigma'][2] / DEG_H:.4f} deg/h")

            with Client([svc.endpoint]) as onboard:
                latest = onboard.latest(serial)
            coeffs = latest["coefficients"]
            write_text_atomic(out / "calibration.json", json.dumps(coeffs, indent=2) + "\n")
            print(f"5. the onboard computer fetched the coefficients of unit {serial} (job "
                  f"{latest['job']}) -> {out / 'calibration.json'}")
            g, s = coeffs["gyro"]["bias"], coeffs["gyro"]["bias_sigma"]
            print("   gyro bias, deg/h   estimate            truth")
            for i in range(3):
                print(f"     {'xyz'[i]}              {g[i] / DEG_H:+.4f} ± {s[i] / DEG_H:.4f}"
                      f"   {sim.truth.gyro.bias[i] / DEG_H:+.4f}")

            cmp_job = laptop.submit_stored(sha, serial, {"truth": sim.truth.to_json()},
                                           kind="compare", instance=job["instance"])
            print(f"6. compare job {cmp_job['id']} on the stored log (smoother and the "
                  "paper's Kalman filter, same prior, with the simulation's truth)")
            _follow(laptop, cmp_job)
            doc = laptop.compare_report(cmp_job["id"])

    from memscal.compare import save_document

    save_document(doc, out / "compare.json")
    paths = write_html(doc, out / "compare.html")
    print()
    print(format_table(doc))
    sets = doc["free_inertial"]["sets"]
    gain = sets["as_logged"]["max_ds_m"] / sets["smoother"]["max_ds_m"]
    print(f"\ndynamic calibration reduced the maximum free-inertial dS {gain:.1f}x "
          "(the paper: 6x)")
    summary = {k: {f: v[f] for f in ("final_ds_m", "max_ds_m",
                                     "equivalent_gyro_drift_rad_s")} for k, v in sets.items()}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    print(f"\nreport: {paths['html']} (plots {', '.join(paths['png'].values())}); "
          f"comparison: {out / 'compare.json'}; summary: {out / 'summary.json'}; total "
          f"{time.perf_counter() - t0:.0f} s")
    print(f"next: `memscal serve --data {svc.data_dir}` and `memscal jobs`, "
          f"`memscal fetch --unit {serial}`; docs/api.md")
    return 0


def _follow(client, job: dict, on_update=None) -> dict:
    final = client.wait(job["id"], progress=Progress(f"job {job['id']}"), on_update=on_update)
    if final["state"] != "done":
        raise SystemExit(f"job {job['id']} {final['state']}: {final['error']}")
    return final


if __name__ == "__main__":
    raise SystemExit(main())
