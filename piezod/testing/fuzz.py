"""Fuzzed requests for the daemon, from what `hello` declares (its `params` and
`reference_params`): valid, boundary and hostile values of every declared parameter of every
command, unknown parameters, and broken envelopes.  Seeded: the same seed, the same requests.

The test suite (tests/test_fuzz_requests.py) and `piezod bench fuzz` both use `Fuzzer`.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Any, Callable

import msgpack
import numpy as np

from piezod.protocol import MAX_ENVELOPE, PROTOCOL_VERSION, readable_id

__all__ = ["Fuzzer", "Fuzzed", "HOSTILE"]

# values no declared parameter takes all of: wrong types, non-finite, huge, nested
HOSTILE: tuple[Any, ...] = (
    None, True, False, "", "1", "x" * 3000, b"\x00\xff", [], [1.0, 2.0], list(range(2000)),
    {}, {"a": 1}, {"nested": {"deep": [1, {"x": None}], "more": {"k": [[]]}}},
    math.nan, math.inf, -math.inf, 2**63, 2**64 - 1, -(2**63), 1e308, -1e308, 5e-324,
    0, 0.0, -0.0, -1, -1.5, 1, 7,
)


@dataclass
class Fuzzed:
    """One request: its frames (envelope first), command and what it was made as
    (`valid`, `boundary`, `hostile`, `unknown`, `envelope`, `retry`)."""

    frames: list[bytes]
    cmd: Any
    kind: str
    rid: Any


class Fuzzer:
    """Requests from `hello`'s declarations.  `context()` gives the daemon's `ids` (known
    trajectory ids) and `time` (s) for plausible values; `no_valid` names commands only ever
    sent with a broken parameter (e.g. shutdown, debug_stall)."""

    def __init__(self, hello: dict[str, Any], seed: int = 0,
                 context: Callable[[], dict[str, Any]] | None = None,
                 no_valid: frozenset[str] = frozenset(), id_prefix: str = "") -> None:
        self.rng = random.Random(seed)
        self.params: dict[str, list[dict[str, Any]]] = hello["params"]
        self.refs: dict[str, list[dict[str, Any]]] = hello["reference_params"]
        self.limits = hello["limits"]
        self.commands = sorted(self.params)
        self.context = context or (lambda: {"ids": [], "time": 0.0})
        self.no_valid = no_valid
        self.prefix = id_prefix
        self.n = 0
        self.sent: list[Fuzzed] = []

    # ------------------------------------------------------------------ values
    def _in_range(self, p: dict[str, Any]) -> Any:
        r = self.rng
        t = p["type"]
        if t == "bool":
            return r.random() < 0.5
        if t == "string":
            return r.choice(p["choices"]) if p.get("choices") else "x"
        if p["name"] == "id":
            ids = self.context()["ids"]
            return r.choice(ids) if ids and r.random() < 0.85 else r.randint(1, 10**6)
        if p["name"] == "at":
            return self.context()["time"] + r.uniform(-1.0, 3.0)
        lo, hi, default = p.get("min"), p.get("max"), p.get("default")
        if default is not None and r.random() < 0.4:
            return default
        if lo is None or hi is None:
            return r.uniform(-10.0, 10.0) if default is None else default * r.uniform(0.5, 2)
        if hi - lo > 1e3 and lo >= 0:                # log-uniform over a wide range
            v = math.exp(r.uniform(math.log(max(lo, 1e-6)), math.log(hi)))
        else:
            v = r.uniform(lo, hi)
        v = min(max(v, lo), hi)
        if p.get("above_min") and v <= lo:
            v = hi
        return int(v) if t == "integer" else v

    def _boundary(self, p: dict[str, Any]) -> Any:
        lo, hi = p.get("min"), p.get("max")
        cands: list[Any] = []
        for b in (lo, hi):
            if b is not None:
                step = max(abs(b) * 1e-9, 1e-12)
                cands += [b, b - step, b + step]
        if p["type"] == "integer":
            cands = [int(round(c)) for c in cands if math.isfinite(c)] + [0, -1, 2**53 + 1]
        if p["type"] == "string":
            cands = [c.upper() for c in p.get("choices") or ["x"]] + [" sat", "open\x00"]
        return self.rng.choice(cands or list(HOSTILE))

    def _value(self, p: dict[str, Any], how: str) -> Any:
        if how == "valid":
            return self._in_range(p)
        if how == "boundary":
            return self._boundary(p)
        return self.rng.choice(HOSTILE)

    # ------------------------------------------------------------------ requests
    def _reference(self, name: str, how: str) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in self.refs[name]:
            if self.rng.random() < 0.3 or (how != "valid" and self.rng.random() < 0.3):
                if how == "valid":
                    d = f["default"]
                    v = ([x * self.rng.uniform(0.8, 1.0) for x in d] if f["type"] == "list"
                         else d * self.rng.uniform(0.5, 1.5))
                    out[f["name"]] = v
                else:
                    out[f["name"]] = self._value({**f, "type": "number"}, how)
        return out

    def _upload(self, how: str) -> tuple[dict[str, Any], list[bytes]]:
        r, lim = self.rng, self.limits
        n = r.choice([1, 2, 3, 50, 500, 2000])
        x0 = r.uniform(lim["x_min"], lim["x_max"])
        x = np.full(n, x0) + 1e-9 * np.sin(np.linspace(0, math.pi, n))
        frames = [x.tobytes()]
        head: dict[str, Any] = {"frame": 1, "dtype": "<f8", "shape": [n]}
        params: dict[str, Any] = {"x": head}
        if r.random() < 0.3:
            frames += [np.zeros(n).tobytes(), np.zeros(n).tobytes()]
            params["v"] = {"frame": 2, "dtype": "<f8", "shape": [n]}
            params["a"] = {"frame": 3, "dtype": "<f8", "shape": [n]}
        if how == "valid":
            return params, frames
        key = r.choice(["frame", "dtype", "shape", "samples", "x"])
        if key == "samples":
            bad = x.copy()
            bad[r.randrange(n)] = r.choice([math.nan, math.inf, 1.0, -1.0])
            frames[0] = bad.tobytes()
        elif key == "x":
            params["x"] = self._value({"name": "x", "type": "frame"}, how)
        else:
            head[key] = r.choice([*HOSTILE, [n + 1], [2**62], [-1], [n, 1], "<f4", ">f8", 0, 9])
        return params, frames

    def _command(self, cmd: str, how: str) -> tuple[dict[str, Any], list[bytes]]:
        r = self.rng
        decl = self.params[cmd]
        if cmd == "load_trajectory":
            if r.random() < 0.5:
                name = r.choice(list(self.refs))
                params: dict[str, Any] = {"name": name, "params": self._reference(name, how)}
                if how != "valid" and r.random() < 0.3:
                    params[r.choice(["name", "params"])] = r.choice(HOSTILE)
                return params, []
            return self._upload(how)
        params = {}
        for p in decl:
            if p["required"] or r.random() < 0.5:
                params[p["name"]] = self._in_range(p)
        if how in ("boundary", "hostile") and decl:
            for p in r.sample(decl, r.randint(1, len(decl))):
                params[p["name"]] = self._value(p, how)
        return params, []

    def _envelope(self, rid: Any) -> tuple[list[bytes], Any]:
        """A broken envelope (the id readable in most)."""
        r = self.rng
        good = {"v": PROTOCOL_VERSION, "id": rid, "cmd": r.choice(self.commands), "params": {}}
        what = r.choice(["v", "id", "cmd", "params", "unknown", "bytes", "list", "big", "keys",
                         "none", "extra"])
        env: Any = dict(good)
        if what == "v":
            env["v"] = r.choice([2, 0, 1.0, True, "1", None, [1], 2**63])
        elif what == "id":
            env["id"] = r.choice([True, False, None, 1.5, [1], {"a": 1}, b"id"])
        elif what == "cmd":
            env["cmd"] = r.choice([5, None, True, ["status"], {"c": 1}, b"status"])
        elif what == "params":
            env["params"] = r.choice(["x", 5, [1, 2], None, True])
        elif what == "unknown":
            env["cmd"] = r.choice(["", "STATUS", "status ", "x" * 5000, "debug_" + "a" * 10])
        elif what == "bytes":
            return [bytes(r.getrandbits(8) for _ in range(r.randint(0, 40)))], None
        elif what == "list":
            env = [PROTOCOL_VERSION, rid, "status"]
        elif what == "big":                       # too large to be read: no id
            return [msgpack.packb({**env, "params": {"pad": "y" * (MAX_ENVELOPE + 10)}})], None
        elif what == "keys":
            return [msgpack.packb({1: 2, "id": rid})], None
        elif what == "none":
            return [b""], None
        else:
            env.pop(r.choice(["v", "id", "cmd"]))
        return [msgpack.packb(env)], readable_id(env)

    def next(self) -> Fuzzed:
        """The next request."""
        r = self.rng
        self.n += 1
        rid: Any = f"{self.prefix}{self.n}" if r.random() < 0.5 else self.n
        u = r.random()
        if u < 0.02 and self.sent:
            f = r.choice(self.sent[-50:])
            return Fuzzed(f.frames, f.cmd, "retry", f.rid)
        if u < 0.08:
            frames, rid = self._envelope(rid)
            f = Fuzzed(frames, None, "envelope", rid)
        else:
            cmd = r.choice(self.commands)
            how = r.choices(["valid", "boundary", "hostile", "unknown"], [4, 2, 3, 1])[0]
            if cmd in self.no_valid:            # never run: an unknown parameter always
                how = "unknown"
            params, data = self._command(cmd, "valid" if how == "unknown" else how)
            if how == "unknown":
                params[r.choice(["xx", "X", "Params", "id2", "seconds ", "velocity"])] = \
                    r.choice(HOSTILE)
            env = {"v": PROTOCOL_VERSION, "id": rid, "cmd": cmd, "params": params}
            f = Fuzzed([msgpack.packb(env), *data], cmd, how, rid)
        self.sent.append(f)
        if len(self.sent) > 200:
            del self.sent[:100]
        return f
