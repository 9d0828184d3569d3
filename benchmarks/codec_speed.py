"""Encode/decode cost of the message codec, per kind and per batch (prints microseconds).

Decode runs ~2 000 times per second in every agent process (measurements, neighbour shares,
control), so its cost is a per-tick budget item. A live agent publishes its shares in batches
(one sample per wake-up, codec.encode_batch, unvalidated: its own messages) and its neighbours
decode them with codec.decode_batch, hence the batch rows: 8 shares as a line4 agent sends them,
each with the team ledger's records (agents/formats/wire.py's share_to_wire).
Run: ``python benchmarks/codec_speed.py`` (from outside the checkout to time a compiled install).
"""

from __future__ import annotations

import argparse
import random
import timeit
from typing import Any

import msgpack

from transport import codec

BATCH = 8


def _per_call_us(stmt, number: int, repeat: int) -> float:
    # min over repeats: the least-disturbed estimate on a shared machine.
    return min(timeit.repeat(stmt, number=number, repeat=repeat)) / number * 1e6


def live_share(k: int, rng: random.Random) -> dict[str, Any]:
    """Agent 2's share of tick ``k`` on line4 (neighbours 1 and 3) with the ledger of all four
    agents, shaped as share_to_wire makes it: 4 records of 4 blocks of running sums each."""
    def vec() -> list[float]:
        return [rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)]

    edges = {1: [2], 2: [1, 3], 3: [2, 4], 4: [3]}
    ledger = [[origin, k // 10, 0, True, [rng.uniform(-300.0, 300.0) for _ in range(12)],
               {str(j): vec() for j in edges[origin]}] for origin in (2, 1, 3, 4)]
    return {"v": 1, "k": k, "t": k * 0.002, "vel": vec(), "deg": 2,
            "zij": {"1": vec(), "3": vec()}, "z": vec(), "xf": None, "xeta": None,
            "omega": rng.uniform(-1.0, 1.0), "ready": 4, "ledger": ledger}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--number", type=int, default=20000, help="calls per repeat")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    print(f"codec: {codec.__file__}")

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

    rng = random.Random(1)
    shares = [live_share(4000 + k, rng) for k in range(BATCH)]
    (payload,) = codec.encode_batch("share", shares, validate_first=False)
    number = max(args.number // BATCH, 1)
    enc = _per_call_us(lambda: codec.encode_batch("share", shares, validate_first=False),
                       number, args.repeat)
    dec = _per_call_us(lambda: codec.decode_batch("share", payload), number, args.repeat)
    raw = _per_call_us(lambda: msgpack.unpackb(payload, raw=False), number, args.repeat)
    print(f"\n{'batch':<10}{'bytes':>7}{'encode us':>11}{'decode us':>11}{'unpackb us':>12}"
          f"{'per share: encode us':>22}{'decode us':>11}")
    print(f"{f'share x{BATCH}':<10}{len(payload):>7}{enc:>11.2f}{dec:>11.2f}{raw:>12.2f}"
          f"{enc / BATCH:>22.2f}{dec / BATCH:>11.2f}")


if __name__ == "__main__":
    main()
