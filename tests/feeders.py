"""Small OpenDSS feeders generated for tests.

``write_generated_feeder`` builds a random radial feeder with three-phase mains,
two-phase and single-phase laterals, wye and delta loads (single- and three-phase),
a capacitor and a delta-wye step-down transformer, so the importer and the estimators
are exercised on more than the one shipped feeder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

LINECODES = """New LineCode.m3 nphases=3 basefreq=60 units=kft
~ rmatrix=[0.0866 | 0.0295 0.0884 | 0.0291 0.0299 0.0874]
~ xmatrix=[0.2042 | 0.0950 0.1985 | 0.0729 0.0802 0.2017]
~ cmatrix=[2.85 | -0.92 3.00 | -0.35 -0.58 2.71]
New LineCode.m2 nphases=2 basefreq=60 units=kft
~ rmatrix=[0.2534 | 0.0859 0.2550]
~ xmatrix=[0.2577 | 0.0940 0.2603]
~ cmatrix=[2.48 | -0.43 2.56]
New LineCode.m1 nphases=1 basefreq=60 units=kft
~ rmatrix=[0.2544]
~ xmatrix=[0.2598]
~ cmatrix=[2.56]
"""


def write_generated_feeder(folder: Path, seed: int = 7, n_main: int = 6,
                           meshed: bool = False) -> Path:
    """Write a generated radial feeder into ``folder``; returns its entry DSS file.

    Args:
        folder: where to write ``gen.dss`` and ``codes.dss``.
        seed: layout and load seed.
        n_main: number of three-phase main-line sections.
        meshed: add one tie line that closes a loop (for the radial check).
    """
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "codes.dss").write_text(LINECODES)
    lines = [
        "Clear",
        "Set DefaultBaseFrequency=60",
        "New Circuit.gen basekv=4.16 bus1=src pu=1.0 r1=0 x1=0.0001 r0=0 x0=0.0001",
        "Redirect codes.dss",
    ]
    prev = "src"
    loads: list[str] = []
    mains = []
    for k in range(1, n_main + 1):
        bus = f"m{k}"
        lines.append(f"New Line.main{k} phases=3 bus1={prev} bus2={bus} linecode=m3 "
                     f"length={rng.uniform(0.3, 0.8):.3f} units=kft")
        mains.append(bus)
        prev = bus
    # three-phase wye and delta loads on the main
    lines.append("New Load.w3 bus1=m2 phases=3 conn=wye model=1 kv=4.16 kw=150 kvar=60")
    lines.append("New Load.d3 bus1=m4 phases=3 conn=delta model=1 kv=4.16 kw=120 kvar=50")
    loads += ["w3", "d3"]
    # a two-phase lateral with a delta load between its phases
    lines.append("New Line.lat2 phases=2 bus1=m3.1.3 bus2=t1.1.3 linecode=m2 length=0.4 "
                 "units=kft")
    lines.append("New Load.dt1 bus1=t1.1.3 phases=1 conn=delta model=1 kv=4.16 kw=60 kvar=25")
    # single-phase laterals with wye loads, two loads on one node
    for k, (ph, start) in enumerate([(1, "m1"), (2, "m3"), (3, "m5"), (2, "m6")]):
        b = f"s{k}"
        lines.append(f"New Line.lat1_{k} phases=1 bus1={start}.{ph} bus2={b}.{ph} linecode=m1 "
                     f"length={rng.uniform(0.2, 0.5):.3f} units=kft")
        lines.append(f"New Load.sw{k} bus1={b}.{ph} phases=1 conn=wye model=1 kv=2.402 "
                     f"kw={rng.uniform(15, 45):.1f} kvar={rng.uniform(5, 20):.1f}")
        loads.append(f"sw{k}")
    lines.append("New Load.sw0b bus1=s0.1 phases=1 conn=wye model=1 kv=2.402 kw=10 kvar=4")
    # a single-phase delta load on a three-phase bus
    lines.append("New Load.dm5 bus1=m5.2.3 phases=1 conn=delta model=1 kv=4.16 kw=40 kvar=15")
    lines.append("New Capacitor.cap1 bus1=m6 phases=3 kvar=150 kv=4.16")
    # delta-wye step-down to 0.48 kV with a wye load behind it
    lines.append("New Transformer.tx1 phases=3 windings=2 xhl=2.0")
    lines.append("~ wdg=1 bus=m6 conn=delta kv=4.16 kva=300 %r=0.6")
    lines.append("~ wdg=2 bus=lv1 conn=wye kv=0.48 kva=300 %r=0.6")
    lines.append("New Load.lvload bus1=lv1 phases=3 conn=wye model=1 kv=0.48 kw=90 kvar=30")
    if meshed:
        lines.append("New Line.tie phases=3 bus1=m2 bus2=m5 linecode=m3 length=1.0 units=kft")
    lines.append("Set VoltageBases=[4.16, 0.48]")
    lines.append("CalcVoltageBases")
    path = folder / "gen.dss"
    path.write_text("\n".join(lines) + "\n")
    return path
