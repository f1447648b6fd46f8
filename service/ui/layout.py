"""What the operator's page draws of a feeder: positions, segments, marks, distances.

Everything comes from the feeder's document (``feeder.json``, format ``dsse-feeder/1``
or ``/2``), every key but buses and branches optional:

- a bus sits at its ``x``/``y`` (OpenDSS ``BusCoords``) where it has them; a bus
  without is placed beside its placed neighbours, and a feeder without any coordinates
  is drawn as a tree from its source (breadth-first from the source bus, with networkx);
- every branch joining two buses is one segment (parallel units are one; a
  three-winding transformer joins its first bus to the other two); a normally open
  switch is a segment of its own kind;
- PMU buses, regulators (their regulated bus), capacitors (``capacitors[]``, else the
  capacitor ``shunts[]``) and open switches are marked;
- the distance of every bus from the source along the network: in km where every line
  has a length (``length_km`` of the branch, else ``length=``/``units=`` of its
  ``New Line`` in the OpenDSS source the document carries); in hops otherwise.

:func:`feeder_view` computes it once per feeder and keeps the JSON.
"""

from __future__ import annotations

import math
import re
import threading
import weakref
from collections.abc import Iterable
from typing import Any

import networkx as nx
import orjson

from grid.feeder import Feeder

_UNIT_KM = {"km": 1.0, "m": 1e-3, "mi": 1.609344, "kft": 0.3048, "ft": 0.3048e-3,
            "in": 2.54e-5, "cm": 1e-5, "mm": 1e-6}
_NEW_LINE = re.compile(r"^\s*new\s+(?:object\s*=\s*)?line\.(\S+)(.*)$", re.IGNORECASE)
_LENGTH = re.compile(r"\blength\s*=\s*([^\s,]+)", re.IGNORECASE)
_UNITS = re.compile(r"\bunits\s*=\s*([a-z]+)", re.IGNORECASE)
_SWITCH = re.compile(r"\bswitch\s*=\s*(y|yes|t|true)\b", re.IGNORECASE)
_GOLDEN_RAD = math.pi * (3.0 - math.sqrt(5.0))

_CACHE: weakref.WeakKeyDictionary[Feeder, bytes] = weakref.WeakKeyDictionary()
_LOCK = threading.Lock()


def feeder_view(feeder: Feeder) -> bytes:
    """The page's drawing of ``feeder`` as JSON bytes (computed once per feeder).

    The document: ``{"feeder", "source_bus", "buses": [names], "phases": [[a, b, c]...],
    "x": [...], "y": [...], "placed": "coordinates" | "computed" | "mixed",
    "edges": [[i, j, kind], ...], "pmus": [i...], "regulators": [{"name", "bus"}],
    "capacitors": [{"name", "bus"}], "open_switches": [{"name", "bus1", "bus2"}],
    "distance": [...], "distance_unit": "km" | "hops", "parent": [i or -1, ...]}``,
    buses by index into ``buses``.
    """
    with _LOCK:
        blob = _CACHE.get(feeder)
        if blob is None:
            blob = orjson.dumps(build_view(feeder.data))
            _CACHE[feeder] = blob
    return blob


def build_view(doc: dict[str, Any]) -> dict[str, Any]:
    """The drawing of a feeder document (see :func:`feeder_view`)."""
    buses = [b["name"] for b in doc["buses"]]
    index = {b: i for i, b in enumerate(buses)}
    edges = _edges(doc, index)
    graph = nx.Graph()
    graph.add_nodes_from(range(len(buses)))
    graph.add_edges_from((i, j) for i, j, _ in edges)
    source = index.get(doc.get("source_bus", ""), 0)
    known = {index[b["name"]]: (float(b["x"]), float(b["y"])) for b in doc["buses"]
             if b.get("x") is not None and b.get("y") is not None}
    pos, placed = _positions(graph, source, known)
    lengths_km = branch_lengths_km(doc)
    distance, unit, parent = _distances(doc, index, graph, source, lengths_km)
    open_switches = [
        {"name": s["name"], "bus1": s["bus1"], "bus2": s["bus2"]}
        for s in doc.get("switches") or [] if s.get("normally_open") and s.get("bus1") in index
        and s.get("bus2") in index]
    capacitors = doc.get("capacitors")
    if capacitors is None:
        capacitors = [s for s in doc.get("shunts") or []
                      if str(s.get("name", "")).lower().startswith("capacitor.")]
    return {
        "feeder": doc["name"],
        "source_bus": buses[source] if buses else None,
        "buses": buses,
        "phases": [list(b.get("phases", [])) for b in doc["buses"]],
        "x": [round(pos[i][0], 3) for i in range(len(buses))],
        "y": [round(pos[i][1], 3) for i in range(len(buses))],
        "placed": placed,
        "edges": [[i, j, kind] for i, j, kind in edges],
        "pmus": sorted({index[p["bus"]] for p in doc.get("pmus") or [] if p.get("bus") in index}),
        "regulators": [{"name": r["name"], "bus": r.get("bus") or r.get("bus2")}
                       for r in doc.get("regulators") or []
                       if (r.get("bus") or r.get("bus2")) in index],
        "capacitors": [{"name": c["name"], "bus": c["bus"]} for c in capacitors
                       if c.get("bus") in index],
        "open_switches": open_switches,
        "distance": [None if d is None else round(d, 6) for d in distance],
        "distance_unit": unit,
        "parent": parent,
    }


def _edges(doc: dict[str, Any], index: dict[str, int]) -> list[tuple[int, int, str]]:
    """One segment per pair of buses joined by branches (the first branch's kind)."""
    seen: dict[tuple[int, int], str] = {}
    for br in doc.get("branches") or []:
        ends = [br.get("bus1"), br.get("bus2"), br.get("bus3")]
        first = index.get(ends[0]) if ends[0] is not None else None
        if first is None:
            continue
        for other in ends[1:]:
            j = index.get(other) if other is not None else None
            if j is None or j == first:
                continue
            seen.setdefault((min(first, j), max(first, j)), br.get("kind", "line"))
    return [(i, j, kind) for (i, j), kind in seen.items()]


def _positions(graph: nx.Graph, source: int, known: dict[int, tuple[float, float]]
               ) -> tuple[dict[int, tuple[float, float]], str]:
    n = graph.number_of_nodes()
    if not known:
        return tree_layout(graph, source), "computed"
    if len(known) == n:
        return dict(known), "coordinates"
    pos = dict(known)
    xs = [p[0] for p in known.values()]
    ys = [p[1] for p in known.values()]
    extent = max(max(xs) - min(xs), max(ys) - min(ys)) or 1.0
    seg = [math.dist(known[i], known[j]) for i, j in graph.edges if i in known and j in known]
    step = (sorted(seg)[len(seg) // 2] if seg else 0.0) or extent / max(math.sqrt(n), 1.0)
    frontier = list(known)
    while frontier:  # breadth-first from every placed bus: beside the one it is reached from
        nxt = []
        for u in frontier:
            k = 0
            for v in graph.neighbors(u):
                if v in pos:
                    continue
                k += 1
                angle = _GOLDEN_RAD * k
                pos[v] = (pos[u][0] + step * math.cos(angle), pos[u][1] + step * math.sin(angle))
                nxt.append(v)
        frontier = nxt
    rest = [v for v in graph.nodes if v not in pos]
    if rest:  # islands without a single coordinate: their own tree, below the rest
        sub = tree_layout(graph.subgraph(rest), rest[0])
        y0 = min(ys) - 0.1 * extent
        scale = extent / max(max((p[0] for p in sub.values()), default=1.0), 1.0)
        for v, (x, y) in sub.items():
            pos[v] = (min(xs) + x * scale, y0 + y * scale * 0.2)
    return pos, "mixed"


def tree_layout(graph: nx.Graph, source: int) -> dict[int, tuple[float, float]]:
    """A one-line diagram of the breadth-first tree from ``source``.

    x is a bus's hops from the source, leaves are one row apart and a bus sits in the
    middle of its children; other components follow below.
    """
    pos: dict[int, tuple[float, float]] = {}
    row = 0.0
    roots = [source] + [min(c) for c in nx.connected_components(graph) if source not in c]
    for root in roots:
        tree = nx.bfs_tree(graph, root)
        depth = nx.single_source_shortest_path_length(tree, root)
        ys: dict[int, float] = {}
        for v in nx.dfs_postorder_nodes(tree, root):
            kids = list(tree.successors(v))
            if kids:
                ys[v] = (ys[kids[0]] + ys[kids[-1]]) / 2.0
            else:
                ys[v] = row
                row += 1.0
        for v in tree.nodes:
            pos[v] = (float(depth[v]), -ys[v])
        row += 1.0
    return pos


def branch_lengths_km(doc: dict[str, Any]) -> dict[str, float | None]:
    """Each branch's length in km (lower-case name); None where it is not known.

    Lines take ``length_km`` where the document has it, else ``length`` and ``units`` of
    their ``New Line`` in the OpenDSS source kept in the document (a line without
    ``units`` has no known length); transformers, switches and reactors are 0 km.
    """
    source = _source_lengths_km(doc)
    out: dict[str, float | None] = {}
    for br in doc.get("branches") or []:
        name = str(br["name"]).lower()
        if br.get("length_km") is not None:
            out[name] = float(br["length_km"])
        elif br.get("kind", "line") != "line":
            out[name] = 0.0
        else:
            out[name] = source.get(name.split(".", 1)[-1])
    return out


def _source_lengths_km(doc: dict[str, Any]) -> dict[str, float | None]:
    files = (doc.get("opendss") or {}).get("files")
    if not isinstance(files, dict):
        return {}
    out: dict[str, float | None] = {}
    for name, text in files.items():
        if not isinstance(text, str) or not str(name).lower().endswith(".dss"):
            continue
        for line in _statements(text):
            m = _NEW_LINE.match(line)
            if m is None:
                continue
            rest = m.group(2)
            if _SWITCH.search(rest):
                out[m.group(1).lower()] = 0.0
                continue
            length, units = _LENGTH.search(rest), _UNITS.search(rest)
            factor = _UNIT_KM.get(units.group(1).lower()) if units else None
            try:
                out[m.group(1).lower()] = (float(length.group(1)) * factor
                                           if length and factor is not None else None)
            except ValueError:
                out[m.group(1).lower()] = None
    return out


def _statements(text: str) -> Iterable[str]:
    """OpenDSS statements, comments removed and ``~``/``more`` continuations joined."""
    current = ""
    for raw in text.splitlines():
        line = raw.split("!", 1)[0].split("//", 1)[0].strip()
        if not line:
            continue
        head = line.split(None, 1)
        if head[0] == "~" or head[0].lower() in ("more", "~"):
            current += " " + (head[1] if len(head) > 1 else "")
            continue
        if line.startswith("~"):
            current += " " + line[1:]
            continue
        if current:
            yield current
        current = line
    if current:
        yield current


def _distances(doc: dict[str, Any], index: dict[str, int], graph: nx.Graph, source: int,
               lengths_km: dict[str, float | None]
               ) -> tuple[list[float | None], str, list[int]]:
    """Distance of every bus from the source, its unit, and its parent on the way there."""
    weights: dict[tuple[int, int], float] = {}
    known = True
    for br in doc.get("branches") or []:
        i, j = index.get(br.get("bus1")), index.get(br.get("bus2"))
        if i is None or j is None or i == j:
            continue
        km = lengths_km.get(str(br["name"]).lower())
        if km is None:
            known = False
            break
        key = (min(i, j), max(i, j))
        weights[key] = min(weights.get(key, km), km)
    unit = "km" if known and weights else "hops"
    n = graph.number_of_nodes()
    parent = [-1] * n
    if n == 0:
        return [], unit, parent

    def weight(u: int, v: int, _: dict[str, Any]) -> float:
        return weights.get((min(u, v), max(u, v)), 0.0) if unit == "km" else 1.0

    preds, dist = nx.dijkstra_predecessor_and_distance(graph, source, weight=weight)
    for v, ps in preds.items():
        if ps:
            parent[v] = ps[0]
    return [dist.get(v) for v in range(n)], unit, parent
