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


def write_field_feeder(folder: Path, loop: bool = True, pv: bool = True) -> Path:
    """Write a small feeder with what field feeders hold; returns its entry DSS file.

    A substation transformer with a tap changer (LTC, RegControl on winding 2), a bank of
    three single-phase regulators between the same two buses, a switched capacitor with
    its CapControl, a closed switch that closes a loop and a normally open one, a
    center-tapped split-phase service transformer with a triplex secondary and 120 V and
    240 V loads, a single-phase delta load given one node, a PV system, and a load that
    follows a loadshape read from a CSV file in a subfolder.
    """
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "codes.dss").write_text(LINECODES + """New LineCode.tpx nphases=2 units=kft
~ rmatrix=[0.49 | 0.14 0.49] xmatrix=[0.26 | 0.22 0.26] cmatrix=[3.4 | -1.7 3.4]
""")
    (folder / "shapes").mkdir(exist_ok=True)
    mult = 0.6 + 0.4 * np.sin(np.linspace(0.0, np.pi, 24)) ** 2
    (folder / "shapes" / "day.csv").write_text("\n".join(f"{m:.4f}" for m in mult) + "\n")
    lines = [
        "Clear",
        "Set DefaultBaseFrequency=60",
        "New Circuit.field basekv=115 bus1=sourcebus pu=1.0 r1=0.1 x1=1.0 r0=0.1 x0=1.0",
        "Redirect codes.dss",
        "New Loadshape.day npts=24 interval=1 mult=(file=shapes/day.csv)",
        "New Transformer.sub phases=3 windings=2 xhl=8 %r=0.5",
        "~ wdg=1 bus=sourcebus conn=delta kv=115 kva=10000",
        "~ wdg=2 bus=sub conn=wye kv=4.16 kva=10000",
        "New RegControl.ltc transformer=sub winding=2 vreg=123 band=2 ptratio=20",
        "New Line.feed phases=3 bus1=sub bus2=r0 linecode=m3 length=0.5 units=kft",
    ]
    for ph, letter in ((1, "a"), (2, "b"), (3, "c")):
        lines.append(f"New Transformer.reg{letter} phases=1 windings=2 bank=reg "
                     f"buses=[r0.{ph} r1.{ph}] conns=[wye wye] kvs=[2.402 2.402] "
                     "kvas=[2000 2000] xhl=0.01 %loadloss=0.00001")
        lines.append(f"New RegControl.creg{letter} transformer=reg{letter} winding=2 vreg=122 "
                     "band=2 ptratio=20 ctprim=700 r=2 x=4")
    lines += [
        "New Line.m1 phases=3 bus1=r1 bus2=m1 linecode=m3 length=0.6 units=kft",
        "New Line.m2 phases=3 bus1=m1 bus2=m2 linecode=m3 length=0.7 units=kft",
        "New Line.m3 phases=3 bus1=m2 bus2=m3 linecode=m3 length=0.5 units=kft",
        "New Line.m4 phases=3 bus1=m1 bus2=m4 linecode=m3 length=0.9 units=kft",
        "New Load.l2 bus1=m2 phases=3 conn=wye model=1 kv=4.16 kw=600 kvar=250 daily=day",
        "New Load.l3 bus1=m3 phases=3 conn=delta model=1 kv=4.16 kw=450 kvar=200",
        "New Load.l4 bus1=m4.1.2 phases=1 conn=wye model=1 kv=2.402 kw=120 kvar=50",
        # a single-phase delta load given one node: OpenDSS connects it to ground
        "New Load.d1 bus1=m4.3 phases=1 conn=delta model=1 kv=4.16 kw=80 kvar=30",
        "New Capacitor.c1 bus1=m3 phases=3 kvar=300 kv=4.16",
        "New CapControl.cc1 element=Line.m3 capacitor=c1 type=voltage ON=118 OFF=126 "
        "ptratio=20",
        # center-tapped service transformer and a triplex secondary
        "New Transformer.ct1 phases=1 windings=3 xhl=2.04 xht=2.04 xlt=1.36 %noloadloss=0.2",
        "~ buses=[m4.3 x1.1.0 x1.0.2] conns=[wye wye wye] kvs=[2.402 0.12 0.12] "
        "kvas=[50 50 50] %rs=[0.6 1.2 1.2]",
        "New Line.tpx1 phases=2 bus1=x1.1.2 bus2=h1.1.2 linecode=tpx length=0.1 units=kft",
        "New Load.h1a bus1=h1.1 phases=1 kv=0.12 kw=4 kvar=1.5 model=1",
        "New Load.h1b bus1=h1.2 phases=1 kv=0.12 kw=3 kvar=1.0 model=1",
        "New Load.h1ab bus1=h1.1.2 phases=1 kv=0.24 kw=6 kvar=2.0 model=1",
        # a normally open switch to a tie bus, and a closed one that closes a loop
        "New Line.tie phases=3 bus1=m3 bus2=t1 linecode=m3 length=0.8 units=kft",
        "New Line.swopen phases=3 bus1=t1 bus2=m4 switch=yes r1=1e-3 r0=1e-3 x1=0 x0=0 "
        "c1=0 c0=0 length=0.001",
        "Open Line.swopen 1",
    ]
    if loop:
        lines += [
            "New Line.ring phases=3 bus1=m4 bus2=m5 linecode=m3 length=0.6 units=kft",
            "New Line.swring phases=3 bus1=m5 bus2=m2 switch=yes r1=1e-3 r0=1e-3 x1=0 x0=0 "
            "c1=0 c0=0 length=0.001",
            "New Load.l5 bus1=m5 phases=3 conn=wye model=1 kv=4.16 kw=200 kvar=80",
        ]
    if pv:
        lines.append("New PVSystem.pv1 phases=3 bus1=m3 kv=4.16 kva=300 pmpp=250 irradiance=0.8 "
                     "pf=1")
    lines += ["Set VoltageBases=[115, 4.16, 0.24]", "CalcVoltageBases"]
    path = folder / "field.dss"
    path.write_text("\n".join(lines) + "\n")
    return path
