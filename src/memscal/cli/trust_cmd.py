"""``memscal trust``: the instances whose signed answers the client verbs believe
(memscal.service.identity). ``memscal serve`` adds its own instance to the trust list of the
user running it and prints its id and key at start; add the instances of other hosts here."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "trust", help="list, add or remove the service instances clients believe",
        description="Client verbs (submit, fetch, status, jobs, ...) believe only answers "
                    "signed by an instance of the trust list (Ed25519; every query carries a "
                    "fresh nonce). `memscal serve` adds itself to the list of the user "
                    "running it; its log prints `memscal trust add ID KEY` for other hosts.")
    p.add_argument("action", choices=("list", "add", "remove"))
    p.add_argument("instance", nargs="?", metavar="ID", help="instance id (add, remove)")
    p.add_argument("key", nargs="?", metavar="KEY",
                   help="the instance's base64 Ed25519 public key (add)")
    p.add_argument("--file", metavar="FILE",
                   help="trust list (default $MEMSCAL_TRUST or ~/.config/memscal/trust.json)")
    p.set_defaults(func=run)


def run(args) -> int:
    from memscal.errors import MemscalError
    from memscal.service.identity import TrustList

    trust = TrustList(args.file)
    if args.action == "list":
        for name, key in sorted(trust.instances.items()):
            print(f"{name}  {key}")
        if not trust.instances:
            print(f"(no trusted instances in {trust.path})")
        return 0
    if not args.instance or (args.action == "add" and not args.key):
        raise MemscalError(f"trust {args.action}: give the instance id"
                           + (" and its key" if args.action == "add" else ""))
    if args.action == "add":
        changed = trust.add(args.instance, args.key)
        print(f"{'added' if changed else 'already trusted:'} {args.instance} ({trust.path})")
        return 0
    if not trust.remove(args.instance):
        raise MemscalError(f"{trust.path}: {args.instance!r} is not in the trust list")
    print(f"removed {args.instance} ({trust.path})")
    return 0
