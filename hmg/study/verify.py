"""Did a rerun reproduce the study? Its figures against a reference (the committed ones, or a directory): verdict
by verdict, interval by interval, file by file, and the first stage of the data where the two machines part.

On one machine the same seed gives the same files, byte for byte; on another the data is the same (the
collection's numerics are portable, `docs/expert.md`) but training and evaluation round differently, so a
rerun is judged by its verdicts (the same, or it did not reproduce) and by its intervals (do they overlap).
"""

from __future__ import annotations

import io
import json
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from hmg.paths import ROOT

INTERVAL = re.compile(r"^\[\s*([^,\]]+),\s*([^,\]]+)\]$")
# The executed notebooks and the make's step times record how a run went (its status lines, its warnings, its
# pace), not what it found: not compared.
EXECUTED = ("notebooks/", "make_times.")
CLAIM_KEY = ("claim", "protocol", "split")


class Reference:
    """The reference figures: a directory, or `git:REV` for the figures committed at a revision."""

    def __init__(self, spec: str, figures: Path):
        self.spec = spec
        if spec.startswith("git:"):
            self.rev, self.prefix = spec[4:] or "HEAD", figures.resolve().relative_to(ROOT).as_posix()
            out = self._git("ls-tree", "-r", "--name-only", self.rev, "--", self.prefix)
            self._names = sorted(p[len(self.prefix) + 1 :] for p in out.decode().splitlines())
        else:
            self.directory = Path(spec)
            if not self.directory.is_dir():
                raise FileNotFoundError(f"--reference {spec}: not a directory, expected figures to compare with")
            self._names = sorted(
                p.relative_to(self.directory).as_posix() for p in self.directory.rglob("*") if p.is_file()
            )
        self._names = [n for n in self._names if not n.startswith(EXECUTED)]
        if not self._names:
            raise FileNotFoundError(f"--reference {spec}: holds no figures")

    def names(self) -> list[str]:
        return self._names

    def read(self, name: str) -> bytes:
        if self.spec.startswith("git:"):
            return self._git("show", f"{self.rev}:{self.prefix}/{name}")
        return (self.directory / name).read_bytes()

    def _git(self, *args: str) -> bytes:
        try:
            return subprocess.run(["git", "-C", str(ROOT), *args], check=True, capture_output=True).stdout
        except (OSError, subprocess.CalledProcessError) as e:
            raise FileNotFoundError(f"--reference {self.spec}: git could not read it ({e})") from None


@dataclass
class Verification:
    reference: str
    identical: list[str] = field(default_factory=list)
    different: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # in the reference, not in the rerun
    extra: list[str] = field(default_factory=list)
    verdicts: list[dict] = field(default_factory=list)  # claim, protocol, split, reference, rerun
    intervals: list[dict] = field(default_factory=list)  # table, row, column, reference, rerun, overlap
    unmatched: list[str] = field(default_factory=list)  # tables whose rows differ, so no interval is compared
    fingerprints: bool = False  # both sides have one
    training: list[dict] = field(default_factory=list)  # per run: the first logged step that differs, or None
    parted: dict | None = None  # the first stage of the data that differs, or None
    machines: tuple[dict, dict] = ({}, {})

    @property
    def same_verdicts(self) -> bool:
        return all(v["reference"] == v["rerun"] for v in self.verdicts)


def verify(figures: str | Path, reference: Reference) -> Verification:
    figures = Path(figures)
    if not figures.is_dir():
        raise FileNotFoundError(f"{figures}: no figures to verify, expected a directory the study wrote (make figures)")
    ours = {p.relative_to(figures).as_posix() for p in figures.rglob("*") if p.is_file()}
    ours = {n for n in ours if not n.startswith(EXECUTED)}
    v = Verification(reference.spec)
    v.extra = sorted(ours - set(reference.names()))
    theirs = {}  # each reference file read once (from git: one process each)
    for name in reference.names():
        if name not in ours:
            v.missing.append(name)
            continue
        theirs[name], mine = reference.read(name), (figures / name).read_bytes()
        (v.identical if theirs[name] == mine else v.different).append(name)
        if name.endswith(".csv") and name != "data_fingerprint.csv":
            _compare_table(name, _csv(theirs[name]), _csv(mine), v)
    if "claims.csv" in reference.names():
        claims = theirs.get("claims.csv") or reference.read("claims.csv")
        v.verdicts = _verdicts(_csv(claims), figures / "claims.csv")
    v.fingerprints = "data_fingerprint.csv" in theirs
    if v.fingerprints:
        v.parted = first_difference(_csv(theirs["data_fingerprint.csv"]), pd.read_csv(figures / "data_fingerprint.csv"))
    for name in theirs:
        if name.endswith("_fingerprint.csv") and name != "data_fingerprint.csv":
            v.training += training_differences(_csv(theirs[name]), pd.read_csv(figures / name))
    if "machine.json" in theirs:
        v.machines = (json.loads(theirs["machine.json"]), json.loads((figures / "machine.json").read_text()))
    return v


def first_difference(reference: pd.DataFrame, rerun: pd.DataFrame) -> dict | None:
    """The first row, in the order of computation, whose hash differs (or that one side lacks), with the
    relative difference of the L1 norms; None where every stage is the same."""
    theirs = {(r.stage, _text(r.clip)): r for r in reference.itertuples()}
    mine = {(r.stage, _text(r.clip)): r for r in rerun.itertuples()}

    def differs(key, r) -> bool:
        return key not in mine or _text(mine[key].sha256) != _text(r.sha256)

    for key, r in theirs.items():
        m = mine.get(key)
        if differs(key, r):
            rel = abs(m.l1 - r.l1) / max(abs(r.l1), 1e-300) if m is not None else float("nan")
            differing = sum(differs(k, t) for k, t in theirs.items())
            return {"stage": key[0], "clip": key[1], "relative_l1": rel, "rows": differing, "of": len(theirs)}
    return None


def training_differences(reference: pd.DataFrame, rerun: pd.DataFrame) -> list[dict]:
    """Per run of the reference, the first logged step whose training loss differs (None: none does)."""
    out = []
    for run, theirs in reference.groupby("run", sort=False):
        mine = rerun[rerun["run"] == run].set_index("step")["train_loss"]
        parted = next(
            (
                (int(r.step), r.train_loss, mine.get(r.step))
                for r in theirs.itertuples()
                if mine.get(r.step) != r.train_loss
            ),
            None,
        )
        out.append({"run": run, "parted": parted})
    return out


def _verdicts(reference: pd.DataFrame, rerun_file: Path) -> list[dict]:
    rerun = pd.read_csv(rerun_file) if rerun_file.is_file() else pd.DataFrame(columns=[*CLAIM_KEY, "verdict"])
    theirs = {tuple(_text(x) for x in r[list(CLAIM_KEY)]): r["verdict"] for _, r in reference.iterrows()}
    mine = {tuple(_text(x) for x in r[list(CLAIM_KEY)]): r["verdict"] for _, r in rerun.iterrows()}
    return [
        {**dict(zip(CLAIM_KEY, k)), "reference": theirs.get(k, "(absent)"), "rerun": mine.get(k, "(absent)")}
        for k in [*theirs, *(k for k in mine if k not in theirs)]
    ]


def intervals(table: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """The table's intervals, each as a (low, high) frame named by its column: a "[low, high]" text column,
    a `low`/`high` pair (or `<x> low`/`<x> high`), or a `± (95%)` half-width beside the value before it."""
    out, cols = {}, list(table.columns)
    for i, c in enumerate(cols):
        values = table[c].dropna()
        if _is_text(table[c]) and len(values) and values.map(lambda x: bool(INTERVAL.match(str(x)))).all():
            pairs = table[c].map(lambda x: INTERVAL.match(str(x)).groups() if INTERVAL.match(str(x)) else (np.nan,) * 2)
            out[c] = pd.DataFrame(pairs.tolist(), columns=["low", "high"], index=table.index).astype(float)
        elif c == "low" or c.endswith(" low"):
            high = c[: -len("low")] + "high"
            if high in cols:
                name = cols[i - 1] if c == "low" and i > 0 else c[: -len(" low")]
                out[name] = pd.DataFrame({"low": table[c].astype(float), "high": table[high].astype(float)})
        elif "±" in c and i > 0:
            value, half = table[cols[i - 1]].astype(float), table[c].astype(float)
            out[cols[i - 1]] = pd.DataFrame({"low": value - half, "high": value + half})
    return out


def _compare_table(name: str, theirs: pd.DataFrame, mine: pd.DataFrame, v: Verification) -> None:
    spans_theirs, spans_mine = intervals(theirs), intervals(mine)
    if not spans_theirs:
        return
    keys_theirs, keys_mine = _row_keys(theirs, spans_theirs), _row_keys(mine, spans_mine)
    if list(theirs.columns) != list(mine.columns) or keys_theirs != keys_mine:
        v.unmatched.append(name)
        return
    for column, span in spans_theirs.items():
        for row, key in enumerate(keys_theirs):
            a, b = span.iloc[row], spans_mine[column].iloc[row]
            if np.isnan([a.low, a.high, b.low, b.high]).any():
                continue
            overlap = max(a.low, b.low) <= min(a.high, b.high)
            v.intervals.append(
                {
                    "table": name,
                    "row": key,
                    "column": column,
                    "reference": (a.low, a.high),
                    "rerun": (b.low, b.high),
                    "overlap": bool(overlap),
                }
            )


def _row_keys(table: pd.DataFrame, spans: dict) -> list[str]:
    """A row's name: its text cells (model, protocol, ...) that are not intervals."""
    text = [c for c in table.columns if _is_text(table[c]) and c not in spans]
    return (
        [" / ".join(_text(x) for x in r) for r in table[text].itertuples(index=False)]
        if text
        else [str(i) for i in range(len(table))]
    )


def _is_text(column: pd.Series) -> bool:
    return not pd.api.types.is_numeric_dtype(column)


def _csv(data: bytes) -> pd.DataFrame:
    return pd.read_csv(io.BytesIO(data))


def _text(x) -> str:
    return "" if x is None or (isinstance(x, float) and np.isnan(x)) else str(x)


def summary(v: Verification, limit: int = 10) -> str:
    """A few lines: the machines, where the data parts, verdicts, intervals and files."""
    lines = [f"against {v.reference}:"]
    ref_m, our_m = v.machines
    if ref_m or our_m:
        lines.append(f"  machines: reference {_machine(ref_m)}; rerun {_machine(our_m)}")
    if not v.fingerprints:
        lines.append("  data: not compared (a side has no data_fingerprint.csv)")
    elif v.parted is None:
        lines.append("  data: every stage of the fingerprint is the same")
    else:
        p = v.parted
        where = f"{p['stage']} of {p['clip']}" if p["clip"] else p["stage"]
        lines.append(
            f"  data: the machines part at the {where} (L1 norms {p['relative_l1']:.1e} apart, relatively); "
            f"{p['rows']} of {p['of']} fingerprint rows differ"
        )
    if v.training:
        parted = [t for t in v.training if t["parted"] is not None]
        lines.append(
            f"  training: {len(v.training) - len(parted)} of {len(v.training)} runs the same at every logged step"
        )
        for t in parted[:limit]:
            step, theirs, mine = t["parted"]
            lines.append(f"    parts: {t['run']} at step {step} (training loss {theirs:.8g} -> {_number(mine)})")
        if len(parted) > limit:
            lines.append(f"    ... and {len(parted) - limit} more")
    same = [x for x in v.verdicts if x["reference"] == x["rerun"]]
    lines.append(f"  verdicts: {len(same)} of {len(v.verdicts)} the same")
    for x in [x for x in v.verdicts if x["reference"] != x["rerun"]]:
        lines.append(f"    differs: {x['claim']} ({x['protocol']}, {x['split']}): {x['reference']} -> {x['rerun']}")
    apart = [x for x in v.intervals if not x["overlap"]]
    lines.append(f"  intervals: {len(v.intervals) - len(apart)} of {len(v.intervals)} overlap the reference's")
    for x in apart[:limit]:
        ref, ours = (f"[{lo:.4g}, {hi:.4g}]" for lo, hi in (x["reference"], x["rerun"]))
        lines.append(f"    apart: {x['table']} {x['row']}, {x['column']}: {ref} -> {ours}")
    if len(apart) > limit:
        lines.append(f"    ... and {len(apart) - limit} more")
    if v.unmatched:
        lines.append(f"  tables with other rows or columns (intervals not compared): {', '.join(v.unmatched)}")
    total = len(v.identical) + len(v.different) + len(v.missing)
    lines.append(f"  files: {len(v.identical)} of {total} byte-identical, {len(v.different)} differ")
    if v.missing:
        lines.append(
            f"    missing from the rerun: {', '.join(v.missing[:limit])}{' ...' if len(v.missing) > limit else ''}"
        )
    if v.extra:
        more = f" and {len(v.extra) - 3} more" if len(v.extra) > 3 else ""
        lines.append(f"    {len(v.extra)} not in the reference: {', '.join(v.extra[:3])}{more}")
    lines.append("verdict: the same verdicts" if v.same_verdicts else "verdict: NOT reproduced (a verdict differs)")
    return "\n".join(lines)


def _number(x) -> str:
    return "(absent)" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.8g}"


def _machine(m: dict) -> str:
    if not m:
        return "(not described)"
    return f"{m.get('processor', '?')}, {m.get('cores', '?')} cores, torch {m.get('torch cpu capability', '?')}"
