"""`sfly keys`: per-vehicle MAVLink 2 signing keys.

    sfly keys generate --sysid N [--force]        new random key, printed once (hex)
    sfly keys set --sysid N (--hex HEX | --passphrase TEXT)
    sfly keys show --sysid N [--reveal]           whether a key is set, its SHA-256 fingerprint
    sfly keys clear --sysid N                     remove the key (signing off at the next start)

Every subcommand takes --state-root DIR (default ~/.local/share/sfly-hil); the key
of vehicle N is <root>/vehicle<N>/signing.key, mode 0600. `--passphrase` derives
the key as MAVProxy's `signing setup PASSPHRASE` does (SHA-256 of the ASCII text),
so a MAVProxy user types the same passphrase there; `--passphrase -` reads it from
the first line of stdin instead of the command line (which `ps` and shell history
see). Errors are one line on stderr; exit status 1, 2 for bad usage.
"""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

from common.errors import SflyError
from common.signing import DEFAULT_STATE_ROOT, KeyStore, check_sysid, fingerprint, parse_hex_key, passphrase_to_key

PROG = "sfly keys"


class _Usage(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):          # one line instead of usage + message
        raise _Usage(message)


def _sysid(text: str) -> int:
    try:
        value = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"sysid must be an integer, got {text!r}") from None
    try:
        return check_sysid(value)
    except SflyError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Per-vehicle MAVLink 2 signing keys.")
    sub = p.add_subparsers(dest="action", required=True, parser_class=_Parser)

    def common(sp):
        sp.add_argument("--sysid", type=_sysid, required=True, help="vehicle MAVLink system id (1..255)")
        sp.add_argument("--state-root", default=str(DEFAULT_STATE_ROOT),
                        help=f"folder holding vehicle<N>/signing.key (default {DEFAULT_STATE_ROOT})")
        return sp

    g = common(sub.add_parser("generate", help="create a random key and print it once (hex)"))
    g.add_argument("--force", action="store_true", help="replace an existing key")
    s = common(sub.add_parser("set", help="store a key given as hex or as a MAVProxy passphrase"))
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--hex", metavar="HEX", help="64 hex characters")
    src.add_argument("--passphrase", metavar="TEXT", help="MAVProxy passphrase ('-': read from stdin)")
    sh = common(sub.add_parser("show", help="whether a key is set, and its SHA-256 fingerprint"))
    sh.add_argument("--reveal", action="store_true", help="also print the key itself")
    common(sub.add_parser("clear", help="remove the key"))
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
    except _Usage as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except SystemExit as exc:            # --help
        return int(exc.code or 0)
    store = KeyStore(args.state_root)
    try:
        return _ACTIONS[args.action](store, args)
    except SflyError as exc:
        print(f"{PROG} {args.action}: error: {exc}", file=sys.stderr)
        return 1


def _generate(store: KeyStore, args) -> int:
    if not args.force and store.load(args.sysid) is not None:
        raise SflyError(f"vehicle {args.sysid} already has a signing key ({store.path_for(args.sysid)}); "
                        f"--force replaces it")
    key = store.generate(args.sysid)
    print(key.hex())
    return 0


def _set(store: KeyStore, args) -> int:
    if args.hex is not None:
        key = parse_hex_key(args.hex)
    else:
        text = args.passphrase
        if text == "-":
            text = sys.stdin.readline().rstrip("\r\n")
        key = passphrase_to_key(text)
    path = store.save(args.sysid, key)
    print(f"vehicle {args.sysid}: signing key set, fingerprint sha256:{fingerprint(key)} ({path})")
    return 0


def _show(store: KeyStore, args) -> int:
    key = store.load(args.sysid)
    path = store.path_for(args.sysid)
    if key is None:
        raise SflyError(f"vehicle {args.sysid} has no signing key ({path})")
    print(f"vehicle {args.sysid}: signing key set, fingerprint sha256:{fingerprint(key)} ({path})")
    if args.reveal:
        print(key.hex())
    return 0


def _clear(store: KeyStore, args) -> int:
    if not store.clear(args.sysid):
        raise SflyError(f"vehicle {args.sysid} has no signing key ({store.path_for(args.sysid)})")
    print(f"vehicle {args.sysid}: signing key removed")
    return 0


_ACTIONS = {"generate": _generate, "set": _set, "show": _show, "clear": _clear}


if __name__ == "__main__":
    sys.exit(main())
