"""The node types sphgraph ships; registered through the entry point group ``sphgraph.nodes``."""
from nodes.boundary import BoxTank
from nodes.control.matcher import Blender, Matcher
from nodes.control.placement import MatchPointPlacement
from nodes.control.recorder import KeyframeRecorder
from nodes.density import DensitySummation
from nodes.dfsph import DfsphSolver
from nodes.emitters import FluidBox, Merge, Sphere
from nodes.eos import LinearEos, TaitEos
from nodes.forces import ArtificialViscosity, Gravity, LaplacianViscosity, PressureForce
from nodes.integrators import SymplecticEuler
from nodes.neighbours import NeighbourSearch
from nodes.outputs import ParticleOutput
from nodes.params import Resolution
from nodes.pcisph import PcisphSolver
from nodes.probes import DamFront
from nodes.solvers import WcsphSolver
from nodes.timestep import CflTimeStep

NODE_TYPES = [
    Resolution, FluidBox, Sphere, Merge, BoxTank, NeighbourSearch, DensitySummation,
    TaitEos, LinearEos, PressureForce, LaplacianViscosity, ArtificialViscosity, Gravity,
    CflTimeStep, WcsphSolver, SymplecticEuler, ParticleOutput, DamFront,
    PcisphSolver, DfsphSolver,
    MatchPointPlacement, KeyframeRecorder, Matcher, Blender,
]
