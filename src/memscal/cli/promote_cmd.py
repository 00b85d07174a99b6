"""``memscal promote JOB --data DIR``: an operator makes a result its unit's latest (on the
service host, through the data folder; the running service answers with it at once)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "promote", help="make a job's result its unit's latest (operator, on the service host)",
        description="A unit's latest coefficients (what `memscal fetch` and the onboard "
                    "computers get) come from its newest result whose verdict is not fail. "
                    "An operator who has checked a failed fit may promote it: it becomes the "
                    "unit's latest now. Works on the data folder of a service (running or "
                    "not); the access to that folder is the operator's authority.")
    p.add_argument("job", metavar="JOB")
    p.add_argument("--data", required=True, metavar="DIR", help="the service's data folder")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from memscal.errors import MemscalError
    from memscal.service.jobstore import JobStore

    db = Path(args.data) / "memscal.sqlite"
    if not db.exists():
        raise MemscalError(f"{args.data}: no memscal service data folder (no memscal.sqlite)")
    store = JobStore(db)
    try:
        row = store.promote(args.job)
    except KeyError:
        raise MemscalError(f"job {args.job!r} has no result in {args.data}") from None
    finally:
        store.close()
    print(f"promoted job {args.job}: now the latest of unit {row['unit']} "
          f"(verdict {row['verdict'] or 'none'})")
    return 0
