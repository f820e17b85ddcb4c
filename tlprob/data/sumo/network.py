"""The simulated intersection: one signalized four-arm arterial crossing, built with netconvert.

Arms point north, east, south and west; each has ``lanes`` lanes per direction, all of them for
through traffic (the paper's host vehicles) and the leftmost shared with permissive left turns,
which yield to the opposing through traffic (so a through driver may wait behind one at green). The
east-west road is the arterial. The signal program (fixed-time or actuated) is written separately by
:mod:`tlprob.data.sumo.signal_plan`, so one network serves every run.
"""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

from tlprob.data.sumo import import_sumo

sumo = import_sumo("sumo")
sumolib = import_sumo("sumolib")

#: Signal groups: one per approach, named by the arm the traffic comes from.
APPROACHES: tuple[str, ...] = ("N", "E", "S", "W")
#: The arm a through movement from each approach leaves on.
OPPOSITE = {"N": "S", "S": "N", "E": "W", "W": "E"}
#: The arm a left turn from each approach leaves on (traffic from the north heads south: its left is east).
LEFT = {"N": "E", "E": "S", "S": "W", "W": "N"}
#: Approaches served by the arterial (longer green, more demand) and by the cross street.
ARTERIAL, CROSS_STREET = ("E", "W"), ("N", "S")
TLS_ID = "C"


@dataclass(frozen=True)
class IntersectionSpec:
    """Geometry of the simulated intersection.

    Attributes:
        arm_length: distance from the junction centre to each arm's end node, m (the approach lane
            is this minus half the junction width; >= 250 m as the paper's data needs).
        lanes: through lanes per direction.
        speed_limit: posted speed, m/s (15.65 m/s = 35 mph).
        stop_line_setback: the painted stop line lies this far before the end of each approach lane
            (where SUMO stops a vehicle at red), m; recorded distances are to the painted line.
    """

    arm_length: float = 320.0
    lanes: int = 2
    speed_limit: float = 15.65
    stop_line_setback: float = 3.0


@dataclass(frozen=True)
class Network:
    """A built network and what the simulator needs to know about it.

    Attributes:
        net_file: the SUMO ``.net.xml``.
        approach_length: length of every approach lane, m; a vehicle at lane position ``p`` on an
            approach is ``approach_length - p`` metres from its stop line.
        links: signal-program link indices of each approach's through movements.
        left_links: signal-program link indices of each approach's left turns (permissive: ``g``).
        n_links: number of links the traffic light controls.
    """

    net_file: Path
    approach_length: float
    links: dict[str, tuple[int, ...]]
    left_links: dict[str, tuple[int, ...]]
    n_links: int

    @staticmethod
    def approach_edge(approach: str) -> str:
        """SUMO id of the incoming edge of ``approach`` (``"N"``, ``"E"``, ``"S"`` or ``"W"``), e.g. ``"N_in"``."""
        return f"{approach}_in"

    @staticmethod
    def route(approach: str, left: bool = False) -> tuple[str, str]:
        """Edges of the through route (or the left turn) from ``approach``."""
        return f"{approach}_in", f"{(LEFT if left else OPPOSITE)[approach]}_out"


def _binary(name: str) -> str:
    path = Path(sumo.SUMO_HOME) / "bin" / name
    return str(path) if path.exists() else name


def build_network(spec: IntersectionSpec, workdir: str | os.PathLike) -> Network:
    """Write the node/edge/connection files, run netconvert and read back lane lengths and link indices."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    coords = {"N": (0, 1), "E": (1, 0), "S": (0, -1), "W": (-1, 0)}
    nodes = [f'  <node id="{TLS_ID}" x="0" y="0" type="traffic_light"/>'] + [
        f'  <node id="{a}" x="{dx * spec.arm_length}" y="{dy * spec.arm_length}"/>' for a, (dx, dy) in coords.items()
    ]
    edges, connections = [], []
    for a in APPROACHES:
        for edge, frm, to in ((f"{a}_in", a, TLS_ID), (f"{a}_out", TLS_ID, a)):
            edges.append(
                f'  <edge id="{edge}" from="{frm}" to="{to}" numLanes="{spec.lanes}" speed="{spec.speed_limit}"/>'
            )
        for lane in range(spec.lanes):
            connections.append(
                f'  <connection from="{a}_in" to="{OPPOSITE[a]}_out" fromLane="{lane}" toLane="{lane}"/>'
            )
        leftmost = spec.lanes - 1
        connections.append(
            f'  <connection from="{a}_in" to="{LEFT[a]}_out" fromLane="{leftmost}" toLane="{leftmost}"/>'
        )
    (workdir / "net.nod.xml").write_text("<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n")
    (workdir / "net.edg.xml").write_text("<edges>\n" + "\n".join(edges) + "\n</edges>\n")
    (workdir / "net.con.xml").write_text("<connections>\n" + "\n".join(connections) + "\n</connections>\n")
    net_file = workdir / "intersection.net.xml"
    cmd = [
        _binary("netconvert"),
        "--node-files",
        "net.nod.xml",
        "--edge-files",
        "net.edg.xml",
        "--connection-files",
        "net.con.xml",
        "--no-turnarounds",
        "true",
        "--no-warnings",
        "true",
        "--output-file",
        net_file.name,
    ]
    done = subprocess.run(cmd, cwd=workdir, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"netconvert failed ({done.returncode}): {done.stderr.strip()}")

    net = sumolib.net.readNet(str(net_file))
    lengths = {net.getEdge(f"{a}_in").getLanes()[i].getLength() for a in APPROACHES for i in range(spec.lanes)}
    if len(lengths) != 1:
        raise RuntimeError(f"approach lanes differ in length: {sorted(lengths)}")
    links: dict[str, list[int]] = {a: [] for a in APPROACHES}
    left_links: dict[str, list[int]] = {a: [] for a in APPROACHES}
    for in_lane, out_lane, index in net.getTLS(TLS_ID).getConnections():
        a = in_lane.getEdge().getID()[0]
        (left_links if out_lane.getEdge().getID() == f"{LEFT[a]}_out" else links)[a].append(index)
    n_links = 1 + max(i for idx in (*links.values(), *left_links.values()) for i in idx)
    return Network(
        net_file=net_file,
        approach_length=lengths.pop(),
        links={a: tuple(sorted(v)) for a, v in links.items()},
        left_links={a: tuple(sorted(v)) for a, v in left_links.items()},
        n_links=n_links,
    )
