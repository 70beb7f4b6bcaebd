"""The guide grid: a coarse occupancy and momentum field over the match-point region, the data
of guided matching (the method and its derivation: docs/control.md, "Guided
matching").

The preview (``control.record``) and the HR run (``control.guide``) put their particles on the
same grid in the same way, so their fields differ only where their fluid does. On a grid of
cubic cells of side ``cell`` over the region, with every particle standing for the cube C_p of
side s (its run's spacing) centred on x_p:

    phi(g) = [ (1/cell^3) sum_p |C_p n cell_g|     ] * K_sigma    volume fraction (1 in the fluid)
    M(g)   = [ (1/cell^3) sum_p |C_p n cell_g| v_p ] * K_sigma    momentum per volume [m/s]

|C_p n cell_g| is the exact overlap volume (separable: a product of three 1-D overlaps), and
K_sigma a normalised Gaussian of standard deviation sigma, applied separably and truncated at
3 sigma. When the tank is known, a cube reaching through a wall is moved inside it first (the
fluid a particle stands for is never beyond the wall; a coarse and a fine lattice then fill the
same box, as in ``sphgraph compare``). A lattice that fills a box gives the same phi at every
spacing, so phi_HR - phi_LR is the difference of the fluids' shapes at the scale sigma, not of
their resolutions. The low-pass velocity is u = M / phi where phi is not small.

Fields are float32 on the run's device; in the ``/guide`` record they are float16, base64.
"""
from __future__ import annotations

import base64
import contextlib
import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from sphgraph.nodes import native_pairs
from sphgraph.nodes.control.guide_block import Block, Cells
from sphgraph.nodes.native_build import GUIDE_KERNELS

TRUNCATE = 3.0        # the Gaussian is cut at TRUNCATE sigma
PHI_FLOOR = 0.05      # below this volume fraction a cell's velocity M / phi is not defined


def magnitude(f: torch.Tensor, dim: int, keepdim: bool = False) -> torch.Tensor:
    """|f| along ``dim``: sqrt of the summed squares (torch's norm over the outer dimension of
    a (3, nx, ny, nz) field is several times slower on the CPU)."""
    return (f * f).sum(dim, keepdim=keepdim).sqrt()


@contextlib.contextmanager
def one_thread():
    """Run the guide's grid work on one CPU thread. Its tensors are small (tens of thousands
    of cells) and its operations many (a conjugate-gradient solve is hundreds of them): split
    over torch's threads each pays a fork-join, and when another process holds a core every one
    of them waits for a descheduled thread. Measured on the obstacle dam break (20 026 HR
    particles, 71 x 22 x 22 cells, docs/control.md): the guide's own time at 2 threads is 1.9x
    its one-thread time on an idle 2-core machine and 100x with two busy processes beside it.
    It sets torch's CPU threads only (a CUDA run is unaffected) and restores them on leaving."""
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def grid_threads(device):
    """The threads of the guide's grid work on ``device``: torch's own where the native kernels
    do it (one call each, not hundreds of small operations; those that split their work over
    threads give the same result at any count), else :func:`one_thread`."""
    if torch.device(device).type != "cpu" or native_kernels() is not None:
        return contextlib.nullcontext()
    return one_thread()


@dataclass(frozen=True)
class GuideGrid:
    """Cell-centred grid: cell (i, j, k) has its centre at lo + (i + 1/2, j + 1/2, k + 1/2) cell."""

    lo: tuple[float, float, float]
    cell: float
    shape: tuple[int, int, int]
    sigma: float
    walls: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    @property
    def cells(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def hi(self) -> tuple[float, ...]:
        return tuple(a + n * self.cell for a, n in zip(self.lo, self.shape))

    def describe(self) -> dict:
        return {"lo": list(self.lo), "cell": self.cell, "shape": list(self.shape),
                "sigma": self.sigma,
                "walls": None if self.walls is None else [list(self.walls[0]),
                                                          list(self.walls[1])]}

    @staticmethod
    def from_description(d: dict) -> "GuideGrid":
        walls = d.get("walls")
        return GuideGrid(tuple(float(v) for v in d["lo"]), float(d["cell"]),
                         tuple(int(v) for v in d["shape"]), float(d["sigma"]),
                         None if walls is None else (tuple(map(float, walls[0])),
                                                     tuple(map(float, walls[1]))))

    def centres(self, device) -> torch.Tensor:
        """Cell centres (cells, 3) float32, in C order over (x, y, z)."""
        axes = [torch.tensor(a, dtype=torch.float64) + (torch.arange(n, dtype=torch.float64)
                                                          + 0.5) * self.cell
                for a, n in zip(self.lo, self.shape)]
        c = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        return c.to(device, torch.float32)

    # -- particles -> grid --------------------------------------------------------------------
    def deposit(self, x: torch.Tensor, v: torch.Tensor, spacing: float) -> torch.Tensor:
        """(4, nx, ny, nz) float32: phi and the three components of M (module docstring),
        before smoothing. Particles outside the grid add only their overlap with it. On the CPU
        the native kernel (``native_guide.cpp``, the same float32 operations in the same order,
        bit for bit), else :meth:`deposit_torch`."""
        return self._deposit(self._inside_walls(x, spacing), v, spacing)

    def _deposit(self, xd: torch.Tensor, v: torch.Tensor, spacing: float, box=None):
        """:meth:`deposit` of positions already inside the walls; ``box`` (a
        :meth:`reach_box`, native kernel only): the fields over those cells alone."""
        ext = native_kernels() if xd.device.type == "cpu" else None
        if ext is None:
            return self.deposit_torch(xd, v, spacing)
        return ext.deposit(xd.contiguous(), v.to(torch.float32).contiguous(), list(self.lo),
                           float(self.cell), float(spacing / self.cell), list(self.shape),
                           [] if box is None else [*box[0], *box[1]])

    def _inside_walls(self, x: torch.Tensor, spacing: float) -> torch.Tensor:
        """Positions (float32) with every cube moved inside the walls, when they are known."""
        xd = x.to(torch.float32)
        if self.walls is not None:
            lo, hi = self._wall_bounds(spacing, x.device)
            xd = torch.maximum(torch.minimum(xd, hi), lo)
        return xd

    def _wall_bounds(self, spacing: float, device="cpu") -> torch.Tensor:
        """(2, 3) float32: the walls' faces less half a cube of side ``spacing``, the bounds
        inside which a cube's centre keeps the cube inside the walls (empty: no walls)."""
        return _wall_bounds(self.walls, spacing, str(torch.device(device)))

    @property
    def reach_cells(self) -> int:
        """The smoothing taps' radius r = ceil(TRUNCATE sigma / cell), in cells."""
        return int(math.ceil(TRUNCATE * self.sigma / self.cell))

    def deposit_torch(self, xd: torch.Tensor, v: torch.Tensor, spacing: float) -> torch.Tensor:
        """:meth:`deposit` as torch operations, of positions already inside the walls (any
        device; the native kernel's reference): the particles in two fixed halves, each
        deposited in order, their grids added (as the native kernel splits them over two
        threads; the same at any thread count)."""
        half = xd.shape[0] // 2
        return (self._deposit_part(xd[:half], v[:half], spacing)
                + self._deposit_part(xd[half:], v[half:], spacing))

    def _deposit_part(self, xd: torch.Tensor, v: torch.Tensor, spacing: float) -> torch.Tensor:
        dev, f32 = xd.device, torch.float32
        n = torch.tensor(self.shape, device=dev)
        w = spacing / self.cell                                     # cube side in cells
        u = (xd - torch.tensor(self.lo, dtype=f32, device=dev)) / self.cell - 0.5 * w
        first = torch.floor(u)
        k = torch.arange(int(math.ceil(w)) + 1, dtype=f32, device=dev)
        cells = first.unsqueeze(-1) + k                             # (N, 3, K)
        overlap = (torch.minimum(u.unsqueeze(-1) + w, cells + 1.0)
                   - torch.maximum(u.unsqueeze(-1), cells)).clamp_min(0.0)
        idx = cells.long()
        inside = (idx >= 0) & (idx < n.view(1, 3, 1))
        overlap = overlap * inside
        idx = idx.clamp_min(0).minimum(n.view(1, 3, 1) - 1)
        kk = idx.shape[-1]
        flat = ((idx[:, 0].view(-1, kk, 1, 1) * self.shape[1]
                 + idx[:, 1].view(-1, 1, kk, 1)) * self.shape[2]
                + idx[:, 2].view(-1, 1, 1, kk)).reshape(-1)
        wt = (overlap[:, 0].view(-1, kk, 1, 1) * overlap[:, 1].view(-1, 1, kk, 1)
              * overlap[:, 2].view(-1, 1, 1, kk)).reshape(xd.shape[0], -1, 1)
        vals = torch.cat([torch.ones_like(xd[:, :1]), v.to(f32)], -1).unsqueeze(1)
        out = torch.zeros((self.cells, 4), dtype=f32, device=dev)
        out.index_add_(0, flat, (wt * vals).reshape(-1, 4))
        return out.t().reshape(4, *self.shape)

    def taps(self, device) -> torch.Tensor:
        """The smoothing's 2 r + 1 normalised Gaussian taps (float64), r = ceil(3 sigma /
        cell); made once per grid and device (callers do not write to them)."""
        return _gaussian_taps(self.sigma, self.cell, self.reach_cells, str(torch.device(device)))

    def smooth(self, f: torch.Tensor) -> torch.Tensor:
        """K_sigma * f for fields (C, nx, ny, nz) float32: separable, normalised, truncated
        Gaussian, zero beyond the grid. On the CPU the native kernel (``native_guide.cpp``,
        float32 rounding apart: 0.83 against 2.95 ms on the obstacle's 34 000-cell grid), else
        :meth:`smooth_torch`."""
        ext = native_kernels() if f.device.type == "cpu" else None
        if ext is None or f.dtype != torch.float32:
            return self.smooth_torch(f)
        g = self.taps(f.device)
        return f if g.numel() == 1 else ext.smooth(f.contiguous(), g.float())

    def smooth_torch(self, f: torch.Tensor) -> torch.Tensor:
        """:meth:`smooth` as grouped convolutions (any device; the native kernel's
        reference)."""
        g = self.taps(f.device).to(f.dtype)
        r = (g.numel() - 1) // 2
        if r == 0:
            return f
        c = f.shape[0]
        out = f.unsqueeze(0)
        for axis in range(3):
            shape = [1, 1, 1, 1, 1]
            shape[2 + axis] = 2 * r + 1
            pad = [0, 0, 0]
            pad[axis] = r
            kernel = g.view(shape).expand(c, *shape[1:]).contiguous()
            out = F.conv3d(out, kernel, padding=tuple(pad), groups=c)
        return out.squeeze(0)

    def fields(self, x: torch.Tensor, v: torch.Tensor, spacing: float) -> torch.Tensor:
        """phi and M (4, nx, ny, nz) of particles (x, v) of the given spacing: the
        :meth:`fields_block` over the whole grid."""
        return self.fields_block(x, v, spacing).whole(self.shape)

    def fields_block(self, x: torch.Tensor, v: torch.Tensor, spacing: float) -> Block:
        """phi and M of particles (x, v) of the given spacing over the cells they reach. On the
        CPU the deposit and the smoothing run over the box of cells the particles' cubes and
        the smoothing reach (:meth:`reach_box`) and every other cell is zero: the same values
        as over the whole grid (the cells beyond the box hold zeros, which add nothing to a
        sum), at the box's cost (the obstacle's HR fields at t = 0.3 s, 42 % of the grid: 3.0
        -> 2.5 ms); elsewhere the whole grid."""
        ext = native_kernels() if x.device.type == "cpu" else None
        if ext is None:
            return Block(self.smooth(self._deposit(self._inside_walls(x, spacing), v, spacing)))
        # the walls, the box and the deposit in one call: the values of _inside_walls,
        # reach_box and _deposit over the box, without their passes and their host read
        f32 = torch.float32
        values, start = ext.deposit_reach(
            x.to(f32).contiguous(), v.to(f32).contiguous(), list(self.lo), float(self.cell),
            float(spacing / self.cell), list(self.shape), self._wall_bounds(spacing),
            self.reach_cells)
        f = self.smooth(values)
        return Block(f, tuple(start)) if start else Block(f)

    def reach_box(self, x: torch.Tensor, spacing: float, inside: bool = False):
        """((i0, j0, k0), (n0, n1, n2)): the cells that particles x (cubes of side ``spacing``,
        moved inside the walls as the deposit moves them; ``inside``: x are so already) touch,
        widened by the smoothing's reach and a cell of rounding each way, within the grid;
        None when that is the whole grid or there are no particles (one host sync). The native
        ``deposit_reach`` of :meth:`fields_block` finds the same box itself: this is its
        reference (tests/test_native_guide.py)."""
        if x.shape[0] == 0:
            return None
        xd = x if inside else self._inside_walls(x, spacing)
        lo_x, hi_x = (b.double().tolist() for b in torch.aminmax(xd, dim=0))
        w = spacing / self.cell
        r = self.reach_cells
        start, size = [], []
        for a in range(3):
            c0 = math.floor((lo_x[a] - self.lo[a]) / self.cell - 0.5 * w) - 1 - r
            c1 = math.floor((hi_x[a] - self.lo[a]) / self.cell + 0.5 * w) + 1 + r
            c0, c1 = max(c0, 0), min(c1, self.shape[a] - 1)
            if c1 < c0:
                return None
            start.append(c0)
            size.append(c1 - c0 + 1)
        return None if tuple(size) == tuple(self.shape) else (tuple(start), tuple(size))

    # -- grid -> particles --------------------------------------------------------------------
    def _corner(self, start: Cells) -> list[float]:
        """The lower corner [m] of the block of cells from ``start``."""
        return [a + i * self.cell for a, i in zip(self.lo, start)]

    def sample(self, f: torch.Tensor, x: torch.Tensor, start: Cells = (0, 0, 0)) -> torch.Tensor:
        """Trilinear values (N, C) of cell-centred fields f (C, n0, n1, n2) over the cells
        from ``start`` (the whole grid by default) at points x (N, 3); the fields fall to zero
        over the half cell beyond the outermost centres. On the CPU the native kernel
        (``native_guide.cpp``, float32 rounding apart), else :meth:`sample_torch`."""
        ext = native_kernels() if f.device.type == "cpu" else None
        lo = self._corner(start)
        if ext is None or f.dtype != torch.float32:
            return self.sample_torch(f, x, lo)
        return ext.sample(f.contiguous(), x.to(torch.float32).contiguous(), lo, float(self.cell))

    def apply_change(self, f: torch.Tensor, x: torch.Tensor, v: torch.Tensor,
                     start: Cells = (0, 0, 0)) -> tuple[torch.Tensor, int, float]:
        """(v + dv, the count of points with S > 0, max |dv|) for the fields f = (dv, S)
        (4, n0, n1, n2) over the cells from ``start`` sampled at x (:meth:`sample`): an
        update's velocity change applied. For float32 v on the CPU one native pass (the same
        values), else :meth:`sample` and tensor operations."""
        ext = native_kernels() if f.device.type == "cpu" else None
        if ext is not None and f.dtype == v.dtype == torch.float32:
            lo = self._corner(start)
            moved, count, square = ext.sample_apply(f.contiguous(),
                                                    x.to(torch.float32).contiguous(),
                                                    v.contiguous(), lo, float(self.cell))
            return moved, count, float(torch.tensor(square, dtype=torch.float32).sqrt())
        d = self.sample(f, x, start)
        dv = d[:, :3]
        largest = float(magnitude(dv, -1).max()) if x.shape[0] else 0.0
        return v + dv.to(v.dtype), int((d[:, 3] > 0).sum()), largest

    def sample_torch(self, f: torch.Tensor, x: torch.Tensor, lo=None) -> torch.Tensor:
        """:meth:`sample` by ``grid_sample`` (any device; the native kernel's reference), the
        fields' first cell's corner at ``lo`` (the grid's by default)."""
        if x.shape[0] == 0:
            return torch.zeros((0, f.shape[0]), dtype=f.dtype, device=f.device)
        lo = torch.tensor(self.lo if lo is None else lo, dtype=torch.float32,
                          device=x.device) + 0.5 * self.cell
        n = torch.tensor(f.shape[1:], dtype=torch.float32, device=x.device)
        span = (n - 1).clamp_min(1) * self.cell
        g = 2.0 * (x.float() - lo) / span - 1.0                  # (N, 3), -1 .. 1 over centres
        g = torch.where(n > 1, g, torch.zeros_like(g))
        grid = g.flip(-1).view(1, -1, 1, 1, 3)                   # grid_sample wants (z, y, x)
        out = F.grid_sample(f.unsqueeze(0), grid, mode="bilinear", padding_mode="zeros",
                            align_corners=True)
        return out.view(f.shape[0], -1).t()

    def gradient(self, psi: torch.Tensor) -> torch.Tensor:
        """Central-difference gradient (3, nx, ny, nz) of a cell field (nx, ny, nz); one-sided
        at the grid's faces."""
        return torch.stack([torch.gradient(psi, spacing=self.cell, dim=a)[0]
                            if psi.shape[a] > 1 else torch.zeros_like(psi) for a in range(3)])


@functools.lru_cache(maxsize=64)
def _gaussian_taps(sigma: float, cell: float, r: int, device: str) -> torch.Tensor:
    """GuideGrid.taps, made once per (sigma, cell, device): a step's updates all smooth with
    the same taps."""
    j = torch.arange(-r, r + 1, dtype=torch.float64, device=device) * cell
    g = torch.exp(-0.5 * (j / sigma) ** 2)
    return g / g.sum()


@functools.lru_cache(maxsize=64)
def _wall_bounds(walls, spacing: float, device: str) -> torch.Tensor:
    """GuideGrid._wall_bounds, made once per (walls, spacing, device)."""
    f32 = torch.float32
    if walls is None:
        return torch.empty(0, dtype=f32, device=device)
    half = 0.5 * spacing
    return torch.stack([torch.tensor(walls[0], dtype=f32, device=device) + half,
                        torch.tensor(walls[1], dtype=f32, device=device) - half])


def native_kernels():
    """The compiled guide-grid kernels (``native_guide.cpp``), or None: ``SPHGRAPH_NATIVE=0``,
    or no build (then one warning, once, and the torch path)."""
    if not native_pairs.enabled():
        return None
    return GUIDE_KERNELS.module_or_warn("the torch path for the guide's grid")


# -- the record's encoding ---------------------------------------------------------------------

def encode(f: torch.Tensor) -> str:
    """float16 little-endian, C order, base64 (the /guide record's fields). By the native
    kernel where it is built (the same text; numpy's conversion and Python's encoder take about
    30 ms for a 260 000-cell frame's fields on a 2-core VM, the preview writing one every 10 ms
    of simulated time), else by numpy and base64."""
    f = f.detach().cpu()
    ext = native_kernels() if f.dtype == torch.float32 else None
    if ext is not None:
        return ext.encode_half(f)
    return base64.b64encode(f.numpy().astype("<f2").tobytes()).decode("ascii")


def decode(text: str, count: int) -> torch.Tensor:
    """The inverse of :func:`encode`: ``count`` float32 values (ValueError if the size differs
    or the text is not base64). By the native kernel where it is built (``native_guide.cpp``:
    Python's base64 decoder takes about 12 ms for a 260 000-cell frame's momentum on a 2-core
    VM, a guide update reading one frame every 10 ms of simulated time), else in Python."""
    ext = native_kernels() if isinstance(text, str) and text.isascii() else None
    if ext is not None:
        return ext.decode_half(text, count)
    raw = base64.b64decode(text.encode("ascii"), validate=True)
    if len(raw) != 2 * count:
        raise ValueError(f"a field holds {len(raw) // 2} values, the grid {count}")
    return torch.from_numpy(np.frombuffer(raw, dtype="<f2").astype(np.float32))
