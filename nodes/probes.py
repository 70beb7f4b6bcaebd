"""Probes: scene metrics logged while a graph runs.

Dam-break surge front (Martin & Moyce 1952): x_front(t) is the largest x reached by fluid
touching the floor, measured from the column's wall, plus half a spacing (a particle's centre is
half a spacing behind the water's edge). It is logged with the dimensionless Z = x_front / a and
T = t sqrt(g / a), a being the initial column width, on ``/metrics/front`` and in ``front.csv``.

Water height at gauges (the wave probes of SPHERIC Test 2, Kleefsman et al. 2005, J. Comput.
Phys. 206, 363-393): along the vertical line through each gauge's (x, z), the fluid's Shepard
occupancy phi(y) = sum_j (m / rho0) W_poly6(|(x, y, z) - x_j|) (1 inside a lattice at rest
by the emitters' mass rule, exactly 0.5 half a spacing above the top layer of a flat one; the
fluid mirrored in the floor completes the kernel there) is sampled every quarter spacing from
the floor up; the water height is where it first falls below 0.5 and stays below for more
than ``bridge`` (1.5 spacings: an air pocket of one missing layer, which reads dry over about
one spacing, does not cut the column short), measured from the floor. Water above such a gap
(spray, a jet passing over the gauge) is not the column's and is not counted; an isolated
particle never reads as water (its phi is at most 0.2). The 0.5 level is DualSPHysics's too
(its GaugeSwl detects the surface at half the reference mass dp^3 rho0). Logged on
``/metrics/gauges`` and in ``gauges.csv``: the time and one height per gauge [m].

Pressure sensors (``probe.pressure``): the pressure at fixed points read as SPH sensors read it
(Monaghan 2005, eq. 2.7 with Shepard's normalisation, as DualSPHysics's MeasureTool does):
p(x) = sum_j V p_j W_poly6(|x - x_j|) / sum_j V W_poly6(|x - x_j|), V = m / rho0, over the
fluid particles; a point where the occupancy sum_j V W is below ``min_occupancy`` is dry and
reads 0 Pa. A single particle's pressure carries the disorder of its own neighbourhood (a
settled column's particles scatter by about 5 % of rho0 g H about the hydrostatic line,
docs/validation.md); the sensor averages over the kernel's neighbourhood, as a transducer
averages over its face. A sensor within a kernel support of a wall reads a one-sided average.
Logged on ``/metrics/pressure`` and in ``pressure.csv``: the time and one pressure per sensor
[Pa].
"""
from __future__ import annotations

import math
from typing import ClassVar

import torch
from pydantic import Field, field_validator, model_validator

from sphgraph.graph import Node, Port
from sphgraph.nodes.frames import FrameClock, FramedSink, LandingParams
from sphgraph.nodes.kernels import poly6
from sphgraph.nodes.schemas import scalar_series_schema
from sphgraph.nodes.search import auto_backend, radius_pairs
from sphgraph.nodes.topics import FRONT_TOPIC, GAUGES_TOPIC, PRESSURE_PROBE_TOPIC
from sphgraph.nodes.types import PARTICLES, SCALAR_FIELD, Particles

# time [s], x_front [m] from the wall, T = t sqrt(g/a), Z = x_front / a
FRONT_FIELDS = {"time": "number", "x_front": "number", "T": "number", "Z": "number"}


def surge_front(p: Particles, wall_x: float, floor_y: float, contact: float) -> float:
    on_floor = p.x[:, 1] <= floor_y + contact
    if not bool(on_floor.any()):
        return 0.0
    return float(p.x[on_floor, 0].max()) - wall_x + 0.5 * p.spacing


class DamFrontParams(LandingParams):
    column_width: float = Field(0.1, gt=0, description="initial column width a [m]")
    wall_x: float = Field(0.0, description="x of the wall the column stands against [m]")
    floor_y: float = Field(0.0, description="y of the tank floor [m]")
    contact: float = Field(1.0, gt=0, le=5, description="'touching the floor' means within this "
                           "many spacings above it")
    rate: float = Field(200.0, gt=0, le=100_000, description="samples per simulated second")
    g: float = Field(9.81, gt=0, description="gravity for T = t sqrt(g/a) [m/s^2]")


class SeriesProbe(FramedSink, Node):
    """A sink that samples the particles ``rate`` times per simulated second (landing on the
    sample times unless ``land`` is false) and logs each sample as one row: on ``topic`` (a
    flat JSON schema) and in the run's ``table`` (CSV). Subclasses give the columns
    (``fields``) and the row (``sample``)."""

    inputs = {"particles": Port(PARTICLES)}
    outputs = {}
    is_sink = True
    topic: ClassVar[str] = ""
    schema_name: ClassVar[str] = ""
    table_name: ClassVar[str] = ""

    def fields(self) -> dict[str, str]:
        raise NotImplementedError

    def sample(self, particles: Particles, **fields) -> dict:
        raise NotImplementedError

    def keep(self, row: dict) -> None:
        self.series.append(row)

    def setup(self, ctx):
        self.clock = FrameClock(self.params.rate, self.params.land)
        fields = self.fields()
        self.columns = list(fields)
        self.channel = ctx.output.channel(self.topic, self.schema_name,
                                          scalar_series_schema(self.schema_name, fields))
        self.table = ctx.output.table(self.table_name, self.columns)
        self.series: list = []

    def run(self, ctx, particles: Particles, **fields):
        if not self.clock.due(particles.time):
            return {}
        row = self.sample(particles, **fields)
        self.keep(row)
        self.channel.write(particles.time, row)
        self.table.append([row[k] for k in self.columns])
        return {}


class DamFront(SeriesProbe):
    type_name = "probe.dam_front"
    description = "Dam-break surge front x_front(t) on /metrics/front and front.csv"
    Params = DamFrontParams
    topic, schema_name, table_name = FRONT_TOPIC, "sphgraph.metrics.Front", "front.csv"

    def fields(self):
        return FRONT_FIELDS

    def keep(self, row):
        self.series.append((row["time"], row["x_front"]))

    def sample(self, particles: Particles, **_) -> dict:
        params = self.params
        xf = surge_front(particles, params.wall_x, params.floor_y,
                         params.contact * particles.spacing)
        t = particles.time
        return {"time": t, "x_front": xf, "T": t * math.sqrt(params.g / params.column_width),
                "Z": xf / params.column_width}


OCCUPIED = 0.5     # phi of the free surface of a flat lattice, half a spacing above its top layer


def occupancy_profile(p: Particles, x: float, z: float, y: torch.Tensor,
                      floor_y: float) -> torch.Tensor:
    """phi at the points (x, y_k, z): sum_j (m / rho0) W_poly6 over the particles and their
    mirror images below the floor (float64). The mirror completes the kernel at the floor as the
    wall samples do in the density, so a column reads the same down to the floor."""
    h = p.support
    xs = p.x.double()
    near = (xs[:, 0] - x) ** 2 + (xs[:, 2] - z) ** 2 < h * h
    c = xs[near]
    if c.shape[0] == 0:
        return torch.zeros_like(y)
    low = c[c[:, 1] < floor_y + h]
    mirror = low.clone()
    mirror[:, 1] = 2 * floor_y - low[:, 1]
    c = torch.cat([c, mirror])
    r2 = (c[None, :, 0] - x) ** 2 + (c[None, :, 2] - z) ** 2 + (c[None, :, 1] - y[:, None]) ** 2
    return poly6(r2, h).sum(1) * (p.mass / p.rest_density)


def water_height(p: Particles, x: float, z: float, floor_y: float, top_y: float,
                 bridge: float = 0.0) -> float:
    """Height above ``floor_y`` at which the occupancy along the vertical line at (x, z) first
    drops below 0.5 for longer than ``bridge`` [m] (linearly interpolated between samples a
    quarter spacing apart); 0 when the floor itself is dry."""
    dy = 0.25 * p.spacing
    n = max(2, int(math.ceil((top_y - floor_y) / dy)) + 1)
    y = floor_y + dy * torch.arange(n, dtype=torch.float64)
    phi = occupancy_profile(p, x, z, y, floor_y).tolist()
    wet = [v >= OCCUPIED for v in phi]
    if not wet[0]:
        return 0.0
    k = 0
    while k + 1 < n:
        if wet[k + 1]:
            k += 1
            continue
        gap_end = k + 1
        while gap_end < n and not wet[gap_end]:
            gap_end += 1
        if gap_end < n and (gap_end - k - 1) * dy <= bridge:
            k = gap_end         # a short dry run inside the column: bridged
            continue
        break
    if k + 1 >= n:
        return float(y[-1]) - floor_y
    f = (phi[k] - OCCUPIED) / (phi[k] - phi[k + 1])     # where phi crosses 0.5
    return float(y[k]) + f * dy - floor_y


class WaterHeightParams(LandingParams):
    gauges: list[tuple[float, float]] = Field(default_factory=lambda: [(0.0, 0.0)],
                                              min_length=1, max_length=64,
                                              description="gauge positions (x, z) [m]")
    names: list[str] | None = Field(None, description="one name per gauge (default H1, H2, ...)")
    floor_y: float = Field(0.0, description="y of the floor the heights are measured from [m]")
    top_y: float = Field(1.0, description="highest y a gauge reads [m] (the tank's lid)")
    bridge: float = Field(1.5, ge=0, le=10, description="dry runs up to this many spacings "
                          "inside the column are bridged (an air pocket of one missing layer "
                          "reads dry over about one spacing)")
    rate: float = Field(50.0, gt=0, le=100_000, description="samples per simulated second")

    @field_validator("names")
    @classmethod
    def _names(cls, v):
        if v is not None and (len(set(v)) != len(v) or any(not n or n == "time" for n in v)):
            raise ValueError("gauge names must be distinct, non-empty and not 'time'")
        return v

    @model_validator(mode="after")
    def _consistent(self):
        if self.names is not None and len(self.names) != len(self.gauges):
            raise ValueError(f"{len(self.names)} names for {len(self.gauges)} gauges")
        if self.top_y <= self.floor_y:
            raise ValueError("top_y must exceed floor_y")
        return self

    def labels(self) -> list[str]:
        return list(self.names) if self.names else [f"H{k + 1}" for k in range(len(self.gauges))]


# the same declaration as DamFront's with its own topic, schema and table: boilerplate by
# design, the shape every SeriesProbe shares
class WaterHeight(SeriesProbe):
    type_name = "probe.water_height"
    description = "Water height at gauges (x, z) on /metrics/gauges and gauges.csv"
    Params = WaterHeightParams
    topic, schema_name, table_name = GAUGES_TOPIC, "sphgraph.metrics.Gauges", "gauges.csv"

    def fields(self):
        return {"time": "number", **{k: "number" for k in self.params.labels()}}

    def sample(self, particles: Particles, **_) -> dict:
        params = self.params
        row = {"time": particles.time}
        for name, (gx, gz) in zip(params.labels(), params.gauges):
            row[name] = water_height(particles, gx, gz, params.floor_y, params.top_y,
                                     params.bridge * particles.spacing)
        return row


BRUTE_PAIRS = 1 << 22   # sensors x particles up to which the sensors' search is brute force


def sensor_pairs(points: torch.Tensor, x: torch.Tensor,
                 radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The (sensor k, particle j) pairs with |points_k - x_j| < radius (the search's float test
    in the particles' dtype), sorted by k, then j. On the CPU with the native search, the
    particles are searched against the few sensors (one pass rejects every particle out of
    their reach) and the pairs sorted by sensor, stably: each sensor's particles stay in
    increasing order, the brute force's order (a sample of four sensors on the obstacle
    preview's 7 128 particles 0.51 -> 0.21 ms, 2-core VM). Elsewhere every distance at once,
    or the cell list beyond BRUTE_PAIRS (which bins all particles first: 1.5-1.8 ms a
    sample, an earlier session's VM)."""
    q = points.to(x.dtype)
    if auto_backend(x.device)[0] == "native":
        j, k = radius_pairs(x, q, radius, backend="native")
        order = torch.sort(k, stable=True).indices
        return k[order], j[order]
    backend = "brute" if q.shape[0] * x.shape[0] <= BRUTE_PAIRS else "cell_list"
    return radius_pairs(q, x, radius, backend=backend)


def sensor_pressure(p: Particles, pressure: torch.Tensor, points: torch.Tensor,
                    min_occupancy: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(pressure, occupancy) at ``points`` (K, 3): the Shepard-normalised SPH interpolation of
    the particles' ``pressure`` (module docstring), float64; 0 Pa where the occupancy is below
    ``min_occupancy``."""
    k = points.shape[0]
    if p.n == 0:
        return torch.zeros(k, dtype=torch.float64), torch.zeros(k, dtype=torch.float64)
    x = p.x.detach().to(points.device)
    i, j = sensor_pairs(points, x, p.support)
    r2 = ((points[i].double() - x[j].double()) ** 2).sum(1)
    w = poly6(r2, p.support) * (p.mass / p.rest_density)
    occupancy = torch.zeros(k, dtype=torch.float64).index_add_(0, i, w)
    weighted = torch.zeros(k, dtype=torch.float64).index_add_(
        0, i, w * pressure.detach().to(points.device)[j].double())
    wet = occupancy >= min_occupancy
    value = torch.where(wet, weighted / occupancy.clamp_min(1e-300), torch.zeros_like(weighted))
    return value, occupancy


class PressureProbeParams(LandingParams):
    points: list[tuple[float, float, float]] = Field(
        default_factory=lambda: [(0.0, 0.0, 0.0)], min_length=1, max_length=256,
        description="sensor positions (x, y, z) [m]")
    names: list[str] | None = Field(None, description="one name per sensor (default P1, P2, ...)")
    min_occupancy: float = Field(0.1, gt=0, le=1, description="below this occupancy "
                                 "sum_j V W a sensor is dry and reads 0 Pa (1 inside the fluid, "
                                 "about 0.5 on a wall's face or at the free surface)")
    rate: float = Field(100.0, gt=0, le=100_000, description="samples per simulated second")

    @field_validator("names")
    @classmethod
    def _names(cls, v):
        if v is not None and (len(set(v)) != len(v) or any(not n or n == "time" for n in v)):
            raise ValueError("sensor names must be distinct, non-empty and not 'time'")
        return v

    @model_validator(mode="after")
    def _consistent(self):
        if self.names is not None and len(self.names) != len(self.points):
            raise ValueError(f"{len(self.names)} names for {len(self.points)} sensors")
        return self

    def labels(self) -> list[str]:
        return list(self.names) if self.names else [f"P{k + 1}" for k in range(len(self.points))]


# the same declaration as DamFront's with its own topic, schema and table: boilerplate by
# design, the shape every SeriesProbe shares
class PressureProbe(SeriesProbe):
    type_name = "probe.pressure"
    description = ("Pressure at sensor points (SPH interpolation, Shepard-normalised) on "
                   "/metrics/pressure and pressure.csv")
    Params = PressureProbeParams
    inputs = {"particles": Port(PARTICLES),
              "pressure": Port(SCALAR_FIELD, "the solver's pressure [Pa]")}
    topic, schema_name, table_name = (PRESSURE_PROBE_TOPIC, "sphgraph.metrics.Pressure",
                                      "pressure.csv")

    def fields(self):
        return {"time": "number", **{k: "number" for k in self.params.labels()}}

    def sample(self, particles: Particles, pressure=None, **_) -> dict:
        points = torch.tensor(self.params.points, dtype=torch.float64, device=particles.device)
        values, _ = sensor_pressure(particles, pressure, points, self.params.min_occupancy)
        return {"time": particles.time,
                **dict(zip(self.params.labels(), (float(v) for v in values.cpu())))}
