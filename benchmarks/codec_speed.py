"""Encode/decode cost of the message codec, per kind (prints microseconds per message).

Decode runs ~2 000 times per second in every agent process (measurements, neighbour shares,
control), so its cost is a per-tick budget item. Run: ``python benchmarks/codec_speed.py``.
"""

from __future__ import annotations

import argparse
import timeit

import msgpack

from transport import codec


def _per_call_us(stmt, number: int, repeat: int) -> float:
    # min over repeats: the least-disturbed estimate on a shared machine.
    return min(timeit.repeat(stmt, number=number, repeat=repeat)) / number * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--number", type=int, default=20000, help="calls per repeat")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    print(f"{'kind':<10}{'bytes':>7}{'encode us':>11}{'decode us':>11}{'unpackb us':>12}"
          f"{'validate us':>13}")
    for kind in sorted(codec.KINDS):
        msg = codec.example(kind)
        payload = codec.encode(kind, msg)
        enc = _per_call_us(lambda kind=kind, msg=msg: codec.encode(kind, msg),
                           args.number, args.repeat)
        dec = _per_call_us(lambda kind=kind, p=payload: codec.decode(kind, p),
                           args.number, args.repeat)
        raw = _per_call_us(lambda p=payload: msgpack.unpackb(p, raw=False),
                           args.number, args.repeat)
        val = _per_call_us(lambda kind=kind, msg=msg: codec.validate(kind, msg),
                           args.number, args.repeat)
        print(f"{kind:<10}{len(payload):>7}{enc:>11.2f}{dec:>11.2f}{raw:>12.2f}{val:>13.2f}")


if __name__ == "__main__":
    main()
