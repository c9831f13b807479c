"""The fuzz engine behind `coop fuzz`: mutation fuzzing of every decoder of outside input, in a watched worker.

Targets: the codec of every message in the wire registry (`shared.wire`: the one production uses), and the
daemons' config loading (on YAML files, through the loaders that agent/ and ego/ register as
`coop.config_loaders` entry points, so this module names neither). A target is any object with a
`name`, `generate(rng) -> bytes` and `run(bytes) -> reason` (`FuzzTarget`); `fuzz` takes a function that
builds them, so targets can come from outside this module. Each case is a valid seed (real encodings, the
shipped configs) mutated at random: at the byte level (flips, interesting bytes, insertions, deletions,
repeats, truncation, splices), at the structure level (a JSON or YAML value swapped for another type, a
boundary number, NaN, deep nesting, a long string, a key removed or added), and for the binary features
message at its header fields. A case passes if the decoder returns, or raises the project's typed error
(`MessageError` for messages and features, `ConfigError` for configs); its reason (the error's `reason`, or
the config error's field) is counted. Any other exception is a finding: its type, the target and the case
number are reported, and the input is written to the findings directory.

The cases run in a worker process that the parent watches: a case that runs longer than the time limit is a
hang; the worker is killed, the case written out, and the run goes on with a new worker. Cases are
reproducible from (seed, case number).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import random
import re
import struct
import tempfile
import time
import traceback
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import yaml

from shared import wire
from shared.config_loader import registered_loaders
from shared.errors import ConfigError, MessageError
from shared.paths import PROJECT_ROOT
from shared.wire import (
    Features,
    Forecast,
    ForecastBatch,
    Header,
    Health,
    Intrinsics,
    MessageSpec,
    PoseEstimate,
    SimTruth,
    Track,
    TrackBatch,
    TruthPedestrian,
    encode,
    encode_features,
)

INTERESTING_BYTES = b'\x00\xff"{}[],:-.0123456789eE\\nNtf \n\t\x7f\x80\xc0'
BOUNDARY_NUMBERS: list[Any] = [0, -1, 1, 2**31, 2**31 + 1, 2**40 + 1, 2**53, 2**63, 2**64, -(2**63), 10**400,
                               1e-300, 1e308, -1e308, 1e4, 1e4 + 1e-9, 100.0, 100.0001, 0.5, -0.0, 1e6, True,
                               False, None]


# --- seeds ---
def message_seeds() -> dict[str, list[bytes]]:
    """Valid encodings of each JSON message, by type name."""
    rng = np.random.default_rng(0)
    cov = np.diag([0.02, 0.02, 0.05])
    tb = [TrackBatch(Header("cam1", 7, 4_000_000_000, 1.6e9), [
        Track(i, rng.normal(size=3), rng.normal(size=3), cov if i % 2 else None, bool(i % 3)) for i in range(n)])
        for n in (0, 1, 5)]
    fc = [Forecast(i, ["cam1", "cam2"], bool(i % 2), 4_000_000_000, 0.4 * i, rng.normal(size=4),
                   rng.normal(size=(12, 2)), np.tile(np.eye(2) * 0.1, (12, 1, 1))) for i in range(3)]
    fb = [ForecastBatch(Header("ego1", 3, 4_000_000_001, 1.6e9), fc[:n], "lstm", [("cam1", 7), ("cam2", 9)])
          for n in (0, 3)]
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pe = [PoseEstimate(Header("ego1", 1, 5, 1.6e9), "cam1", "cam2", R, np.array([1.0, 0.0, 0.5]), "estimated",
                       True, 0.2, 0.01, 120, 0.7, 1.6e9)]
    he = [Health(Header("ego1", 2, 5, 1.6e9), {"ticks": 10, "late": 1}, {"cam1": 0.01}, {"fuse_ms": 0.3}, "ok")]
    peds = [TruthPedestrian(i, rng.normal(size=3), 0.4 * i, bool(i % 2), bool(i % 3)) for i in range(3)]
    st = [SimTruth("cam1", 5, 2.0, peds[:n], {"cam2": (R, np.array([1.0, 0.0, 0.5]))} if n else {}) for n in (0, 3)]
    return {"TrackBatch": [encode(m) for m in tb], "ForecastBatch": [encode(m) for m in fb],
            "PoseEstimate": [encode(m) for m in pe], "Health": [encode(m) for m in he],
            "SimTruth": [encode(m) for m in st]}


def feature_seeds() -> list[bytes]:
    """Valid features messages: without keypoints, with and without depth and distortion."""
    rng = np.random.default_rng(1)
    out = []
    for n, depth, dist in ((0, False, ()), (3, True, ()), (20, True, (0.1, -0.05, 0.001, 0.0, 0.01)),
                           (8, False, (0.1, 0.0, 0.0, 0.0))):
        kp = np.column_stack([rng.uniform(0, 639, n), rng.uniform(0, 479, n)]).astype(np.float32)
        f = Features(kp, rng.integers(0, 8, n).astype(np.uint8), rng.integers(0, 256, (n, 32)).astype(np.uint8),
                     rng.uniform(0.5, 8, n).astype(np.float32) if depth else None,
                     Intrinsics(525.0, 525.0, 319.5, 239.5, dist), (640, 480), 1.2, "cam1", 3, 1.6e9)
        out.append(encode_features(f))
    return out


def config_seeds() -> dict[str, list[str]]:
    """Shipped YAML configs by kind (ego, agent), as text."""
    ego, agent = [], []
    for d in (PROJECT_ROOT / "configs", PROJECT_ROOT / "deploy" / "config"):
        for p in sorted(d.glob("*.yaml")):
            text = p.read_text()
            if p.name.startswith("ego"):
                ego.append(text)
            elif p.name.startswith("agent"):
                agent.append(text)
    ego.append("forecaster: {kind: constant_velocity}\nbudget: {tick_budget_ms: 100, min_samples: 5}\n"
               "bus: {mode: client, connect: [tcp/10.0.0.2:7447], tls_root_ca: ca.crt}\n")
    return {"ego": ego, "agent": agent or ["site: demo\ncamera: cam1\n"]}


# --- mutations ---
def mutate_bytes(rng: random.Random, data: bytes, others: list[bytes]) -> bytes:
    b = bytearray(data)
    for _ in range(rng.choice((1, 1, 2, 3, 8))):
        op = rng.randrange(8)
        pos = rng.randrange(len(b) + 1)
        if op == 0 and b:
            i = min(pos, len(b) - 1)
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1 and b:
            b[min(pos, len(b) - 1)] = rng.choice(INTERESTING_BYTES)
        elif op == 2:
            b[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 9)))
        elif op == 3 and b:
            del b[pos:pos + rng.randrange(1, 17)]
        elif op == 4 and b:
            chunk = b[pos:pos + rng.randrange(1, 33)]
            b[pos:pos] = chunk * rng.randrange(1, 64)
        elif op == 5:
            del b[pos:]
        elif op == 6 and others:
            other = rng.choice(others)
            j = rng.randrange(len(other) + 1)
            b = b[:pos] + bytearray(other[j:])
        else:  # a run of one interesting byte: deep nesting, long numbers, long strings
            b[pos:pos] = bytes([rng.choice(INTERESTING_BYTES)]) * rng.randrange(1, 3000)
    return bytes(b)


def random_value(rng: random.Random, depth: int = 0) -> Any:
    k = rng.randrange(10)
    if k < 3:
        return rng.choice(BOUNDARY_NUMBERS)
    if k == 3:
        return rng.choice(["", "x" * rng.randrange(1, 300), "cam1", "coop.TrackBatch", "../../etc/passwd", "\u0000",
                           "é", "a" * 70, "lstm", "peer", "constant_velocity", "tcp/127.0.0.1:7447"])
    if k == 4:
        return float("nan") if rng.random() < 0.5 else rng.choice([float("inf"), float("-inf")])
    if k == 5 and depth < 3:
        return [random_value(rng, depth + 1) for _ in range(rng.randrange(0, 12))]
    if k == 6 and depth < 3:
        return {rng.choice(["a", "p", "id", "schema", "x" * 80, "tracks"]): random_value(rng, depth + 1)
                for _ in range(rng.randrange(0, 4))}
    if k == 7:
        nest: Any = 0
        for _ in range(rng.choice((10, 100, 1000, 5000))):
            nest = [nest]
        return nest
    if k == 8:
        return rng.uniform(-1e5, 1e5)
    return rng.randrange(-10, 10**6)


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if len(prefix) >= 8:  # inside a deep nest: one node stands for the rest
        return out
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:16]):
            out += _paths(v, (*prefix, i))
    return out


def mutate_structure(rng: random.Random, obj: Any) -> Any:
    """Change one to three nodes of a JSON-like tree: replace, delete, add a key, duplicate a list item."""
    for _ in range(rng.choice((1, 1, 2, 3))):
        paths = _paths(obj)
        path = rng.choice(paths)
        if not path:
            obj = random_value(rng) if rng.random() < 0.1 else obj
            continue
        parent = obj
        for p in path[:-1]:
            parent = parent[p]
        last = path[-1]
        op = rng.randrange(5)
        if op <= 1:
            parent[last] = random_value(rng)
        elif op == 2:
            del parent[last]
        elif op == 3 and isinstance(parent, dict):
            parent[rng.choice(["extra", "bogus", "x" * 70, "cov", "version"])] = random_value(rng)
        elif isinstance(parent, list):
            parent.insert(last, parent[last])
            if rng.random() < 0.3:
                parent.extend([parent[last]] * rng.randrange(1, 600))
        else:
            parent[last] = random_value(rng)
    return obj


def mutate_json(rng: random.Random, seed: bytes, others: list[bytes]) -> bytes:
    if rng.random() < 0.4:
        return mutate_bytes(rng, seed, others)
    obj = mutate_structure(rng, json.loads(seed))
    try:
        text = json.dumps(obj, allow_nan=True, separators=(",", ":") if rng.random() < 0.7 else (", ", ": "))
    except (ValueError, RecursionError):
        return seed
    return text.encode()


_FEATURE_FIELDS: list[tuple[int, str, list[Any]]] = [(4, "H", [0, 2, 0xFFFF]), (6, "H", [2, 3, 0x8000]), (8, "I", [0, 1, 10_000, 10_001, 2**32 - 1]),
                   (12, "H", [0, 31, 33]), (14, "H", [3, 6, 14, 0xFFFF]), (16, "H", [0, 65, 0xFFFF]),
                   (18, "H", [0, 1, 8193]), (20, "H", [0, 8192, 0xFFFF]), (22, "H", [1]),
                   (32, "d", [float("nan"), -1.0, 1e300]), (40, "d", [1.0, 4.0, 4.0001, float("inf")]),
                   (48, "d", [0.0, -525.0, float("nan"), 1e12]), (64, "d", [-1.0, 1e9, float("nan")])]


def mutate_features(rng: random.Random, seed: bytes, others: list[bytes]) -> bytes:
    b = bytearray(seed)
    if rng.random() < 0.5:
        for _ in range(rng.choice((1, 2))):
            off, fmt, values = rng.choice(_FEATURE_FIELDS)
            struct.pack_into("<" + fmt, b, off, rng.choice(values))
        if rng.random() < 0.5:
            return bytes(b)
    if rng.random() < 0.3 and len(b) > 88:  # corrupt the arrays: NaN keypoints, negative depth, big octaves
        i = rng.randrange(80, len(b) - 4)
        struct.pack_into("<f", b, i, rng.choice([float("nan"), -5.0, 1e30, 3e3]))
        return bytes(b)
    return mutate_bytes(rng, bytes(b), others)


def mutate_yaml(rng: random.Random, seed: str) -> bytes:
    r = rng.random()
    if r < 0.35:
        return mutate_bytes(rng, seed.encode(), [])
    if r < 0.45:
        tricks = ["a: &a [1, 2]\nb: *a\n", "!!python/object:os.system {}\n", "site: !!binary aGVsbG8=\n",
                  "agents: &x [cam1, *x]\n", "? [a, b]\n: 1\n", "%YAML 9.9\n---\nsite: demo\n", "---\n---\n",
                  "site: demo\nsite: lab\n", "\t- tab\n", "[" * rng.choice((10, 1000, 20000)),
                  "a: 2001-12-14t21:59:43.10-05:00\n", "x: " + "9" * 5000 + "\n"]
        return (seed + "\n" + rng.choice(tricks)).encode() if rng.random() < 0.5 else rng.choice(tricks).encode()
    obj: Any = yaml.safe_load(seed) or {}
    obj = mutate_structure(rng, obj)
    try:
        return yaml.safe_dump(obj, allow_unicode=rng.random() < 0.5).encode()
    except (yaml.YAMLError, RecursionError, ValueError):
        return seed.encode()


# --- the targets ---
class FuzzTarget(Protocol):
    """What the engine fuzzes: `generate(rng)` makes one input; `run(data)` feeds it to the code under test and
    returns the outcome's reason ("ok" if accepted), raising anything but the typed error on an escape."""

    name: str

    def generate(self, rng: random.Random) -> bytes: ...

    def run(self, data: bytes) -> str: ...


@dataclass
class Target:
    """A FuzzTarget made of two functions."""

    name: str
    generate: Callable[[random.Random], bytes]
    run: Callable[[bytes], str]  # the outcome's reason ("ok" if accepted); raises on an escape


SENDERS = {"cam1", "cam2", "ego1"}  # the senders the TrackBatch target knows (the ego checks its agents')


def message_target(spec: MessageSpec[Any], seeds: list[bytes], all_seeds: list[bytes]) -> Target:
    """The codec of one wire message, on mutations of `seeds` (`all_seeds` for splices)."""
    senders = SENDERS if spec is wire.TRACK_BATCH else None

    def run(data: bytes) -> str:
        try:
            spec.decode(data, senders)
        except MessageError as exc:
            return exc.reason
        return "ok"

    if spec.schema is None:  # the binary features message
        return Target(f"wire.decode[{spec.name}]", lambda rng: mutate_features(rng, rng.choice(seeds), seeds), run)
    return Target(f"wire.decode[{spec.name}]", lambda rng: mutate_json(rng, rng.choice(seeds), all_seeds), run)


def message_targets() -> list[Target]:
    """One target per message of the wire registry, in registry order."""
    msgs = message_seeds()
    everything = [s for v in msgs.values() for s in v]
    return [message_target(spec, feature_seeds() if spec is wire.FEATURES else msgs[spec.type.__name__], everything)
            for spec in wire.REGISTRY]


_FIELD = re.compile(r"([A-Za-z_]\w*)(\[\d+\])?[.:\[]")
_PHRASES = [("not valid YAML", "yaml"), ("not UTF-8", "encoding"), ("expected a mapping at the top", "top_level"),
            ("unknown field", "unknown_field"), ("characters: a config file", "too_large"),
            ("top level:", "cross_field"), ("cannot read", "unreadable")]


def config_reason(message: str, path: Path) -> str:
    """A short key for a ConfigError: the kind of problem, or the top-level field it is about."""
    rest = message[len(str(path)):] if message.startswith(str(path)) else message
    rest = rest.lstrip(": ")
    for phrase, key in _PHRASES:
        if rest.startswith(phrase):
            return key
    m = _FIELD.match(rest)
    return f"field:{m.group(1)}" if m else "other"


def config_target(kind: str, seeds: list[str], workdir: Path) -> Target:
    """Loading an ego or agent config from a YAML file in `workdir`, on mutations of the shipped configs."""
    loader = registered_loaders()[kind]
    path = workdir / f"{kind}.yaml"

    def run(data: bytes) -> str:
        path.write_bytes(data)
        try:
            loader(path)
        except ConfigError as exc:
            return config_reason(str(exc), path)
        return "ok"

    return Target(f"config.load_{kind}_config", lambda rng: mutate_yaml(rng, rng.choice(seeds)), run)


def build_targets(workdir: Path) -> Sequence[FuzzTarget]:
    """Every decoder of outside input: the wire registry's messages, then the ego and agent configs."""
    cfg = config_seeds()
    configs = [config_target("ego", cfg["ego"], workdir), config_target("agent", cfg["agent"], workdir)]
    return [*message_targets(), *configs]


def case_input(targets: Sequence[FuzzTarget], seed: int, i: int) -> tuple[FuzzTarget, bytes]:
    """Case `i` of a run with `seed`: its target (round-robin) and input (from a per-case generator)."""
    rng = random.Random(seed * 1_000_003 + i)
    t = targets[i % len(targets)]
    try:
        return t, t.generate(rng)
    except RecursionError:  # a mutation nested the seed too deep to serialise: fuzz its text instead
        return t, t.generate(random.Random(-(seed * 1_000_003 + i)))


# --- running, watched ---
@dataclass
class Totals:
    cases: int = 0
    reasons: dict[str, Counter[str]] = field(default_factory=dict)
    escapes: list[tuple[int, str, str, str]] = field(default_factory=list)  # case, target, type, traceback
    hangs: list[tuple[int, str]] = field(default_factory=list)
    max_case_s: float = 0.0
    slowest: tuple[int, str] = (-1, "")


REPORT_EVERY = 500  # cases per report from the worker: what a killed worker loses, and runs again


def _worker(seed: int, start: int, end: int, skip: frozenset[int], current: Any, out: Any, workdir: str,
            make_targets: Callable[[Path], Sequence[FuzzTarget]]) -> None:
    """Cases start..end-1 but `skip`; sends ("chunk", upto, cases, reasons, escapes, max_s, slowest) every
    REPORT_EVERY cases and ("done",) at the end. `current` holds the case running (for the watchdog)."""
    targets = make_targets(Path(workdir))

    def fresh() -> tuple[dict[str, Counter[str]], list[tuple[int, str, str, str]]]:
        return {t.name: Counter() for t in targets}, []

    reasons, escapes = fresh()
    max_s, slowest, n = 0.0, (-1, ""), 0
    for i in range(start, end):
        if i in skip:
            continue
        current.value = i
        t, data = case_input(targets, seed, i)
        t0 = time.perf_counter()
        try:
            reasons[t.name][t.run(data)] += 1
        except Exception as exc:  # a finding: anything but the typed errors
            reasons[t.name]["ESCAPED:" + type(exc).__name__] += 1
            if len(escapes) < 50:
                escapes.append((i, t.name, type(exc).__name__, traceback.format_exc(limit=4)))
        dt = time.perf_counter() - t0
        if dt > max_s:
            max_s, slowest = dt, (i, t.name)
        n += 1
        if n == REPORT_EVERY or i == end - 1:
            out.put(("chunk", i + 1, n, {k: dict(v) for k, v in reasons.items()}, escapes, max_s, slowest))
            reasons, escapes = fresh()
            max_s, slowest, n = 0.0, (-1, ""), 0
    out.put(("done",))


def fuzz(cases: int, seed: int = 0, time_limit: float = 2.0, findings: Path | None = None,
         make_targets: Callable[[Path], Sequence[FuzzTarget]] = build_targets) -> Totals:
    """Run `cases` cases in a watched worker process; returns the totals (see the module docstring).
    `make_targets(workdir)` builds the targets (in the worker, and again to write out a finding).

    A case still running after `time_limit` s is a hang: the worker is killed and a new one runs the cases
    since its last report again, without the hung one. The targets' scratch folder is removed afterwards."""
    with tempfile.TemporaryDirectory(prefix="coop-fuzz-", ignore_cleanup_errors=True) as workdir:
        return _fuzz_in(workdir, cases, seed, time_limit, findings, make_targets)


def _fuzz_in(workdir: str, cases: int, seed: int, time_limit: float, findings: Path | None,
             make_targets: Callable[[Path], Sequence[FuzzTarget]]) -> Totals:
    """fuzz with the scratch folder `workdir`."""
    ctx = mp.get_context("fork")
    totals = Totals()
    start = 0  # every case before this one is accounted for
    skip: set[int] = set()
    while start < cases:
        current = ctx.Value("q", -1)
        out: Any = ctx.Queue()
        proc = ctx.Process(target=_worker, args=(seed, start, cases, frozenset(skip), current, out, workdir,
                                                 make_targets), daemon=True)
        proc.start()
        last, since = -1, time.monotonic()
        done = False
        while not done:
            try:
                msg = out.get(timeout=0.1)
            except Exception:  # queue.Empty
                msg = None
            if msg is not None and msg[0] == "chunk":
                _, upto, n, reasons, escapes, max_s, slowest = msg
                totals.cases += n
                for name, counts in reasons.items():
                    totals.reasons.setdefault(name, Counter()).update(counts)
                totals.escapes += escapes
                if max_s > totals.max_case_s:
                    totals.max_case_s, totals.slowest = max_s, slowest
                start = upto
                continue
            if msg is not None:  # ("done",)
                proc.join()
                start = cases
                done = True
                continue
            now_i = current.value
            if now_i != last:
                last, since = now_i, time.monotonic()
            elif now_i >= 0 and time.monotonic() - since > time_limit:
                proc.kill()
                proc.join()
                t, data = case_input(make_targets(Path(workdir)), seed, now_i)
                totals.hangs.append((now_i, t.name))
                totals.cases += 1
                totals.reasons.setdefault(t.name, Counter())["HUNG"] += 1
                _save(findings, f"hang-{now_i}-{t.name}", data)
                skip.add(now_i)
                done = True
            elif not proc.is_alive() and out.empty():
                raise RuntimeError(f"fuzz worker died at case {now_i} (exit {proc.exitcode})")
    if findings is not None and totals.escapes:
        targets = make_targets(Path(workdir))
        for i, name, typ, _ in totals.escapes:
            _save(findings, f"escape-{i}-{typ}-{name}", case_input(targets, seed, i)[1])
    return totals


def _save(findings: Path | None, name: str, data: bytes) -> None:
    if findings is not None:
        findings.mkdir(parents=True, exist_ok=True)
        (findings / re.sub(r"[^\w.\-\[\]]", "_", name)).write_bytes(data)
