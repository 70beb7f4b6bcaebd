"""Particle output: the fluid as ``foxglove.PointCloud`` on ``/particles`` (float32 x, y, z,
speed) at ``fps`` frames per simulated second, so a run opens in Foxglove."""
from __future__ import annotations

from pydantic import Field

from graph import Node, NodeParams, Port
from nodes.frames import FrameClock
from nodes.schemas import POINTCLOUD_SCHEMA, pointcloud_message
from nodes.types import PARTICLES, Particles


class ParticleOutputParams(NodeParams):
    fps: float = Field(30.0, gt=0, le=10_000, description="frames per simulated second")
    topic: str = Field("/particles", pattern=r"^/", description="MCAP topic")


class ParticleOutput(Node):
    type_name = "output.particles"
    description = "Writes particles to MCAP as foxglove.PointCloud (x, y, z, speed)"
    inputs = {"particles": Port(PARTICLES)}
    outputs = {}
    Params = ParticleOutputParams
    is_sink = True

    def setup(self, ctx):
        self.clock = FrameClock(self.params.fps)
        self.channel = ctx.output.channel(self.params.topic, "foxglove.PointCloud",
                                          POINTCLOUD_SCHEMA)

    def next_event(self, t):
        return self.clock.next_event(t)

    def run(self, ctx, particles: Particles):
        if not self.clock.due(particles.time):
            return {}
        x = particles.x.detach().float().cpu()
        speed = particles.v.detach().float().norm(dim=-1).cpu()
        self.channel.write(particles.time, pointcloud_message(
            particles.time, {"x": x[:, 0], "y": x[:, 1], "z": x[:, 2], "speed": speed}))
        return {}
