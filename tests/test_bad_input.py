"""Issue 13, item 1: every bad input through the real CLI, in a subprocess.

One table: each case builds its inputs in a fresh folder (a valid bundle from test_bundle, a
site file, a file in the way), runs ``python -m tz3d.cli ...`` and must end with exit code 2,
a message that names the culprit (option or file, key/channel/row, allowed range), no
traceback, nothing written to ``--out`` and every input file's bytes unchanged. The cases
run four at a time (each is mostly interpreter start-up).
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from tests.test_bundle import CASES as READER_CASES
from tests.test_bundle import FILES, MANIFEST


def write_bundle(folder: Path, manifest: str = MANIFEST, files: dict | None = None) -> Path:
    d = folder / "b"
    d.mkdir()
    (d / "bundle.toml").write_text(manifest)
    for k, v in {**FILES, **(files or {})}.items():
        (d / k).write_text(v)
    return d


def manifest(old: str, new: str) -> Callable[[Path], None]:
    assert old in MANIFEST, old

    def build(folder: Path) -> None:
        write_bundle(folder, MANIFEST.replace(old, new, 1))
    return build


def reader_case(mutate) -> Callable[[Path], None]:
    def build(folder: Path) -> None:
        mutate(write_bundle(folder))
    return build


def site_file(text: str | bytes) -> Callable[[Path], None]:
    def build(folder: Path) -> None:
        p = folder / "site.toml"
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return build


def nothing(folder: Path) -> None:
    pass


@dataclass
class Case:
    name: str
    argv: list[str]  # {b} the bundle, {site} the site file, {out} the output folder, {f} a plain file
    words: list[str]  # the message must hold each
    build: Callable[[Path], None] = nothing
    out: str = "{root}/out"  # what --out points at
    forbidden: list[str] = field(default_factory=list)  # words the message must not hold


COMPARE = ["compare", "--data", "{b}"]
BAD = [
    # CLI options (each reaches the same declared ranges as the site file)
    Case("run --dt 1.0", ["run", "--dt", "1.0"], ["--dt", "1.0", "[1e-06, 0.01]", "analysis.time_step_s"]),
    Case("run --dt 0", ["run", "--dt", "0"], ["--dt", "0 s"]),
    Case("run --dt -1e-3", ["run", "--dt=-1e-3"], ["--dt", "-1e-3"]),
    Case("run --dt nan", ["run", "--dt", "nan"], ["--dt", "nan"]),
    Case("diagnose --dt 1e9", ["diagnose", "--data", "{b}", "--dt", "1e9"], ["--dt", "1e9"], write_bundle),
    Case("settle --sleepers 99", ["settle", "--traffic-mgt", "0.01", "--sleepers", "99"], ["--sleepers", "99", "1..48"]),
    Case("settle --traffic-mgt nan", ["settle", "--traffic-mgt", "nan"], ["--traffic-mgt", "nan"]),
    Case("static --mesh-size 0", ["static", "--model", "3d", "--mesh-size", "0"],
         ["--mesh-size", "0 m", "[0.02, 2]", "solid3d.mesh_size_m"]),
    Case("bench --receptance-points 0", ["bench", "--receptance-points", "0"],
         ["--receptance-points", "[3, 2000]", "solid3d.receptance_points"]),
    Case("calibrate --iterations 0", ["calibrate", "--model", "3d", "--data", "{b}", "--iterations", "0"],
         ["--iterations", "0", "1 to 10000"], write_bundle),
    Case("receptance --at 250", ["receptance", "--at", "250"], ["--at", "250", "1..47"]),
    Case("synth --noise nan", ["synth", "--noise", "nan"], ["--noise", "nan", "[0, 0.5]"]),
    Case("synth --noise -1", ["synth", "--noise", "-1"], ["--noise", "-1"]),
    Case("synth --set sleepers=[99]", ["synth", "--effect", "voided_sleepers", "--set", "sleepers=[99]",
                                       "--set", "gaps_m=[0.001]"], ["sleepers", "99", "1..48"]),
    # site files
    Case("site: negative EI", ["run", "--config", "{site}"], ["site.toml", "rail.bending_stiffness_n_m2", "allowed range"],
         site_file("[rail]\nbending_stiffness_n_m2 = -1.0\n")),
    Case("site: binary file", ["run", "--config", "{site}"], ["site.toml", "not a UTF-8"],
         site_file(b"\xff\xfe\x00\x01binary")),
    Case("site: time step 1 s", ["run", "--config", "{site}"], ["site.toml", "analysis.time_step_s", "allowed range"],
         site_file("[analysis]\ntime_step_s = 1.0\n")),
    Case("site: unknown key", ["run", "--config", "{site}"], ["site.toml", "solver", "allowed top-level keys"],
         site_file("[solver]\ndt_s = 1.0\n")),
    # output folders
    Case("run --out FILE", ["run"], ["--out", "not a folder"], lambda d: (d / "file").write_text("x"),
         out="{root}/file"),
    Case("compare --out inside the bundle", COMPARE, ["--out", "bundle"], write_bundle, out="{root}/b/out"),
    Case("synth --out an existing bundle", ["synth"], ["--force"], write_bundle, out="{root}/b"),
    # bundles: through compare, before any run
    Case("bundle: channel at sleeper 99", COMPARE, ["disp-s5", "outside the modelled track", "99"],
         manifest('location = { sleeper = 5 }\nfile = "disp.csv"', 'location = { sleeper = 99 }\nfile = "disp.csv"')),
    Case("bundle: excitation at sleeper -40", COMPARE, ["rec-b", "excitation", "-40"],
         manifest("excitation = { sleeper = 25", "excitation = { sleeper = -40")),
    Case("bundle: excitation at sleeper 250", COMPARE, ["rec-b", "excitation", "250"],
         manifest("excitation = { sleeper = 25", "excitation = { sleeper = 250")),
    Case("bundle: garbage manifest", COMPARE, ["bundle.toml"],
         lambda d: write_bundle(d, "this is [not toml = \n")),
    Case("bundle: binary manifest", COMPARE, ["bundle.toml", "not a UTF-8"],
         lambda d: (write_bundle(d) / "bundle.toml").write_bytes(b"\xff\xfe\x00garbage")),
    Case("bundle: file /etc/passwd", COMPARE, ["disp-s5", "inside the bundle folder"],
         manifest('file = "disp.csv"', 'file = "/etc/passwd"'), forbidden=["root:"]),
    Case("bundle: file ../other", COMPARE, ["disp-s5", "inside the bundle folder"],
         manifest('file = "disp.csv"', 'file = "../other/disp.csv"')),
    Case("bundle: valid_hz outside the data", COMPARE, ["rec-b", "valid_hz", "fewer than 2"],
         manifest("valid_hz = [20.0, 500.0]", "valid_hz = [1000.0, 2000.0]")),
    Case("bundle: sleeper spacing 0.65 m", COMPARE, ["sleeper_spacing_m = 0.65", "0.6"],
         manifest('name = "test"', 'name = "test"\nsleeper_spacing_m = 0.65')),
    Case("bundle: mm written as m", COMPARE, ["disp-s5", "unit slip"],
         lambda d: write_bundle(d, files={"disp.csv": "time_s,value\n0.0,0.1\n0.001,2.5\n0.002,0.3\n"})),
    *[Case(f"bundle: {name}", COMPARE, words, reader_case(mutate)) for name, mutate, words in READER_CASES],
]


def digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def run_case(case: Case, root: Path) -> str | None:
    """None when the case holds, else what went wrong."""
    root.mkdir()
    case.build(root)
    before = digest(root)
    fill = {"b": str(root / "b"), "site": str(root / "site.toml"), "root": str(root)}
    out = Path(case.out.format(**fill))
    existed = out.exists()
    argv = [a.format(**fill) for a in case.argv] + ["--out", str(out)]
    p = subprocess.run([sys.executable, "-m", "tz3d.cli", *argv], capture_output=True, text=True, timeout=120)
    problems = []
    if p.returncode != 2:
        problems.append(f"exit {p.returncode}")
    problems += [f"no {w!r}" for w in case.words if w not in p.stderr]
    problems += [f"shows {w!r}" for w in case.forbidden if w in p.stderr]
    if "Traceback" in p.stderr:
        problems.append("traceback")
    if not existed and out.exists():
        problems.append(f"wrote {out}")
    if digest(root) != before:
        problems.append("changed the input files")
    return f"{case.name}: {', '.join(problems)}\n  stderr: {p.stderr.strip()[:400]}" if problems else None


def test_every_bad_input_exits_2_naming_the_culprit_and_writes_nothing(tmp_path):
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda ic: run_case(ic[1], tmp_path / f"case{ic[0]}"), enumerate(BAD)))
    failures = [r for r in results if r]
    assert not failures, "\n".join(failures)
