// The guide's grid fields (guide_grid.py): the particles' deposit as cubes, the separable
// Gaussian smoothing, the trilinear sampling at the particles, and the match points' region
// weights W and S on the grid.
#pragma once

#include "guide_common.h"

namespace {

// torch.maximum(torch.minimum(x, hi), lo) of one value: a NaN stays NaN
inline float inside_walls(float x, float lo, float hi) {
  const float m = std::isnan(x) ? x : (x < hi ? x : hi);
  return std::isnan(m) ? m : (m > lo ? m : lo);
}

// The particles' cubes along one axis a, for particles [p0, p0 + n) (DEPOSIT_CHUNK at most):
// ov[k * DEPOSIT_CHUNK + q] the overlap of particle p0 + q's cube with its k-th cell (0 for a
// cell outside the grid) and id[...] that cell's index in the box, clamped into it
// (deposit_inside's arithmetic, below, particle by particle, in loops of their own that the
// AVX2 clone runs over eight particles an instruction: GUIDE_CLONES). A cell index is taken
// from the float clamped to [-1, n_a] first (a NaN to -1), so that it fits an int32: the
// overlaps and whether a cell is inside the grid are the same as by the unclamped int64; the
// id differs only for a cell at or beyond 2^63 cells or +inf (its overlap 0, so never used).
constexpr int64_t DEPOSIT_CHUNK = 256;

GUIDE_CLONES
void cube_axis(const float* __restrict X, const float* walls, int a, int64_t p0, int64_t n,
               float flo, float fcell, float half_w, float fw, int K, int64_t n_a,
               int64_t b_lo, int64_t b_hi, float* __restrict ov, int32_t* __restrict id) {
  float u[DEPOSIT_CHUNK];
  if (walls) {
    const float wl = walls[a], wh = walls[3 + a];
    for (int64_t q = 0; q < n; ++q)
      u[q] = (inside_walls(X[3 * (p0 + q) + a], wl, wh) - flo) / fcell - half_w;
  } else {
    for (int64_t q = 0; q < n; ++q) u[q] = (X[3 * (p0 + q) + a] - flo) / fcell - half_w;
  }
  const float top = static_cast<float>(n_a);
  const int32_t lo32 = static_cast<int32_t>(b_lo), hi32 = static_cast<int32_t>(b_hi);
  const int32_t n32 = static_cast<int32_t>(n_a);
  for (int k = 0; k < K; ++k) {
    float* __restrict o = ov + k * DEPOSIT_CHUNK;
    int32_t* __restrict d = id + k * DEPOSIT_CHUNK;
    const float fk = static_cast<float>(k);
    for (int64_t q = 0; q < n; ++q) {
      const float uq = u[q];
      const float c = std::floor(uq) + fk;
      float ol = std::min(uq + fw, c + 1.0f) - std::max(uq, c);
      ol = ol > 0.0f ? ol : 0.0f;
      const float cc = c >= 0.0f ? (c < top ? c : top) : -1.0f;
      const int32_t i = static_cast<int32_t>(cc);
      const bool inside = i >= 0 && i < n32;
      o[q] = inside ? ol : 0.0f;      // ol * (inside ? 1 : 0): ol is finite and >= +0
      d[q] = std::min(std::max(i, lo32), hi32) - lo32;
    }
  }
}

// (4, nx, ny, nz): phi and M of particles deposited as cubes of side w cells by their exact
// overlaps with the cells (GuideGrid.deposit's float32 operations in its order: per particle,
// its K^3 cells in C order, so every cell's sum is the torch path's index_add_ order; the two
// halves of the particles on two threads, their grids added). x: (N, 3)
// float32, clamped inside the walls already or, when ``walls`` (lo[3], then hi[3]) is given,
// here; lo: the grid's corner; v: (N, 3) float32.
// `box` (empty: the whole grid): (i0, j0, k0, n0, n1, n2), the grid's cells i0 .. i0 + n0 - 1
// (and so on) that every particle's cube lies in; the result is then those cells alone,
// (4, n0, n1, n2), the same values (the same arithmetic in grid coordinates; the adds of a
// zero weight, which the whole grid puts on its edge cells, go to the box's edge cells: the
// box lies in the grid, so clamping to it clamps to the grid too).
Tensor deposit_inside(Tensor x, Tensor v, std::vector<double> lo, double cell, double w,
                      std::vector<int64_t> shape, std::vector<int64_t> box, const float* walls) {
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3 && v.sizes() == x.sizes(), "x, v: (N, 3)");
  TORCH_CHECK(x.scalar_type() == torch::kFloat && v.scalar_type() == torch::kFloat, "float32");
  TORCH_CHECK(lo.size() == 3 && shape.size() == 3, "lo and shape: three values");
  if (box.empty()) box = {0, 0, 0, shape[0], shape[1], shape[2]};
  TORCH_CHECK(box.size() == 6, "box: (i0, j0, k0, n0, n1, n2)");
  for (int a = 0; a < 3; ++a)
    TORCH_CHECK(box[a] >= 0 && box[3 + a] >= 1 && box[a] + box[3 + a] <= shape[a],
                "box: cells outside the grid");
  for (int a = 0; a < 3; ++a)
    TORCH_CHECK(shape[a] < (int64_t{1} << 30), "shape: fewer than 2^30 cells along an axis");
  x = x.contiguous();
  v = v.contiguous();
  const int64_t N = x.size(0), cells = box[3] * box[4] * box[5];
  const int64_t b_lo[3] = {box[0], box[1], box[2]};
  const int64_t b_hi[3] = {box[0] + box[3] - 1, box[1] + box[4] - 1, box[2] + box[5] - 1};
  const int K = static_cast<int>(std::ceil(w)) + 1;
  Tensor out = torch::empty({4, box[3], box[4], box[5]}, x.options());
  const float* X = x.data_ptr<float>();
  const float* V = v.data_ptr<float>();
  const float fcell = static_cast<float>(cell), fw = static_cast<float>(w);
  const float half_w = static_cast<float>(0.5 * w);
  const float flo[3] = {static_cast<float>(lo[0]), static_cast<float>(lo[1]),
                        static_cast<float>(lo[2])};
  // the particles in two fixed halves, each into its own grid, then summed: the same result at
  // any thread count (GuideGrid.deposit_torch sums the same halves)
  // (each zeroed by the thread that fills it; the sum written by both threads)
  Tensor second = torch::empty_like(out);
  float* const half_grids[2] = {out.data_ptr<float>(), second.data_ptr<float>()};
  const int64_t bounds[3] = {0, N / 2, N};
  at::parallel_for(0, 2, 1, [&](int64_t hb, int64_t he) {
  for (int64_t half = hb; half < he; ++half) {
  float* o = half_grids[half];
  std::fill(o, o + 4 * cells, 0.0f);
  std::vector<float> ovs(3 * K * DEPOSIT_CHUNK);
  std::vector<int32_t> ids(3 * K * DEPOSIT_CHUNK);
  std::vector<float> ov(3 * K);
  std::vector<int64_t> id(3 * K);
  for (int64_t p0 = bounds[half]; p0 < bounds[half + 1]; p0 += DEPOSIT_CHUNK) {
    const int64_t n = std::min(DEPOSIT_CHUNK, bounds[half + 1] - p0);
    for (int a = 0; a < 3; ++a)
      cube_axis(X, walls, a, p0, n, flo[a], fcell, half_w, fw, K, shape[a], b_lo[a], b_hi[a],
                ovs.data() + a * K * DEPOSIT_CHUNK, ids.data() + a * K * DEPOSIT_CHUNK);
    for (int64_t q = 0; q < n; ++q) {
      const int64_t p = p0 + q;
      for (int a = 0; a < 3; ++a)
        for (int k = 0; k < K; ++k) {
          ov[a * K + k] = ovs[(a * K + k) * DEPOSIT_CHUNK + q];
          id[a * K + k] = ids[(a * K + k) * DEPOSIT_CHUNK + q];
        }
      // a cell the cube does not overlap along some axis would add a zero (+-0 to a sum that
      // starts at +0 and so never is -0: nothing), so it is skipped
      const float vals[4] = {1.0f, V[3 * p], V[3 * p + 1], V[3 * p + 2]};
      for (int kx = 0; kx < K; ++kx) {
        if (ov[kx] == 0.0f) continue;
        for (int ky = 0; ky < K; ++ky) {
          if (ov[K + ky] == 0.0f) continue;
          for (int kz = 0; kz < K; ++kz) {
            if (ov[2 * K + kz] == 0.0f) continue;
            const int64_t flat = (id[kx] * box[4] + id[K + ky]) * box[5] + id[2 * K + kz];
            const float wt = (ov[kx] * ov[K + ky]) * ov[2 * K + kz];
            for (int ch = 0; ch < 4; ++ch) o[ch * cells + flat] += wt * vals[ch];
          }
        }
      }
    }
  }
  }
  });
  float* O = half_grids[0];
  const float* S2 = half_grids[1];
  at::parallel_for(0, 4 * cells, 16384, [&](int64_t b, int64_t e) {
    for (int64_t q = b; q < e; ++q) O[q] += S2[q];
  });
  return out;
}

Tensor deposit(Tensor x, Tensor v, std::vector<double> lo, double cell, double w,
               std::vector<int64_t> shape, std::vector<int64_t> box) {
  return deposit_inside(x, v, lo, cell, w, shape, box, nullptr);
}

// The HR run's deposit of one update in one call (GuideGrid.fields_block): the positions x
// (N, 3) float32 moved inside the walls (``bounds``: (2, 3) float32, the walls' faces less half
// a cube, as GuideGrid._inside_walls computes them; empty: no walls), the box of cells their
// cubes and the smoothing's ``reach`` (cells) touch with a cell of rounding each way
// (GuideGrid.reach_box's double arithmetic on the positions' float32 extremes), and the
// deposit over that box. Returns (fields, start): start empty when the box is the whole grid
// (or there are no particles, or none reach the grid), and the fields then the whole grid's.
// The same values as those three steps in torch and Python, without their passes over the
// particles and their host read.
std::tuple<Tensor, std::vector<int64_t>> deposit_reach(Tensor x, Tensor v, std::vector<double> lo,
                                                        double cell, double w,
                                                        std::vector<int64_t> shape,
                                                        Tensor bounds, int64_t reach) {
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3 && x.scalar_type() == torch::kFloat,
              "x: (N, 3) float32");
  TORCH_CHECK(lo.size() == 3 && shape.size() == 3, "lo and shape: three values");
  TORCH_CHECK(bounds.numel() == 0 || (bounds.numel() == 6 &&
                                      bounds.scalar_type() == torch::kFloat),
              "bounds: (2, 3) float32 or empty");
  x = x.contiguous();
  const int64_t n = x.size(0);
  const float* walls = nullptr;
  if (bounds.numel() == 6) {
    bounds = bounds.contiguous();
    walls = bounds.data_ptr<float>();
  }
  std::vector<int64_t> box;
  if (n > 0) {
    // the extremes per axis of the positions inside the walls: the walls' clamp of the raw
    // extremes (the clamp is monotonic), these taken 24 values (8 particles) at a time, lane
    // by lane, so that the loop vectorises; a NaN anywhere is an error, as the Python steps'
    // floor of a NaN extreme was
    const float* X = x.data_ptr<float>();
    const int64_t m = 3 * n, body = m / 24 * 24;
    float lane_lo[24], lane_hi[24];
    for (int j = 0; j < 24; ++j) lane_lo[j] = lane_hi[j] = X[j % 3];
    int nan = 0;
    for (int64_t i = 0; i < body; i += 24)
      for (int j = 0; j < 24; ++j) {
        const float d = X[i + j];
        lane_lo[j] = d < lane_lo[j] ? d : lane_lo[j];
        lane_hi[j] = d > lane_hi[j] ? d : lane_hi[j];
        nan |= d != d;
      }
    float mn[3] = {X[0], X[1], X[2]}, mx[3] = {X[0], X[1], X[2]};
    for (int j = 0; j < 24; ++j) {
      mn[j % 3] = std::min(mn[j % 3], lane_lo[j]);
      mx[j % 3] = std::max(mx[j % 3], lane_hi[j]);
    }
    for (int64_t i = body; i < m; ++i) {
      mn[i % 3] = std::min(mn[i % 3], X[i]);
      mx[i % 3] = std::max(mx[i % 3], X[i]);
      nan |= X[i] != X[i];
    }
    TORCH_CHECK(!nan, "x: NaN");
    if (walls)
      for (int a = 0; a < 3; ++a) {
        mn[a] = inside_walls(mn[a], walls[a], walls[3 + a]);
        mx[a] = inside_walls(mx[a], walls[a], walls[3 + a]);
      }
    std::vector<int64_t> start(3), size(3);
    bool whole = true, none = false;
    for (int a = 0; a < 3; ++a) {
      TORCH_CHECK(std::isfinite(mn[a]) && std::isfinite(mx[a]), "x: not finite");
      // in double and clamped to the grid before any cast (Python's integers are exact: a
      // position far beyond the grid gives a cell far beyond it, never an overflow)
      const double lo_x = static_cast<double>(mn[a]), hi_x = static_cast<double>(mx[a]);
      const double top = static_cast<double>(shape[a] - 1);
      const double f0 = std::floor((lo_x - lo[a]) / cell - 0.5 * w) - 1.0 - reach;
      const double f1 = std::floor((hi_x - lo[a]) / cell + 0.5 * w) + 1.0 + reach;
      const double c0 = std::max(f0, 0.0), c1 = std::min(f1, top);
      if (c1 < c0) {
        none = true;
        break;
      }
      start[a] = static_cast<int64_t>(c0);
      size[a] = static_cast<int64_t>(c1) - start[a] + 1;
      whole = whole && size[a] == shape[a];
    }
    if (!none && !whole) box = {start[0], start[1], start[2], size[0], size[1], size[2]};
  }
  Tensor out = deposit_inside(x, v, lo, cell, w, shape, box, walls);
  return {out, box.empty() ? std::vector<int64_t>{} : std::vector<int64_t>(box.begin(),
                                                                           box.begin() + 3)};
}

// One (channel c, x plane p) of smooth (below): its x pass from the 2r + 1 input planes
// around p into xs, its y pass into ys, its z pass into `out` (the plane's ny * nz values);
// `line` holds nz + 2r values, zero at both ends. Compiled for AVX2 too (GUIDE_CLONES).
GUIDE_CLONES
void smooth_plane(const float* __restrict in, float* __restrict out, float* __restrict xs,
                  float* __restrict ys, float* __restrict line, const float* g, int64_t r,
                  int64_t nx, int64_t ny, int64_t nz, int64_t c, int64_t p) {
  const int64_t plane = ny * nz;
  // x: xs = sum_t g[t] f[c, p + t - r, :, :]
  std::fill(xs, xs + plane, 0.0f);
  const int64_t t0 = std::max<int64_t>(0, r - p);
  const int64_t t1 = std::min<int64_t>(2 * r, r + (nx - 1 - p));
  for (int64_t t = t0; t <= t1; ++t) {
    const float gt = g[t];
    const float* __restrict sp = in + (c * nx + p + t - r) * plane;
    for (int64_t q = 0; q < plane; ++q) xs[q] += gt * sp[q];
  }
  // y: ys[y, :] = sum_t g[t] xs[y + t - r, :]
  for (int64_t y = 0; y < ny; ++y) {
    float* __restrict dp = ys + y * nz;
    std::fill(dp, dp + nz, 0.0f);
    const int64_t u0 = std::max<int64_t>(0, r - y);
    const int64_t u1 = std::min<int64_t>(2 * r, r + (ny - 1 - y));
    for (int64_t t = u0; t <= u1; ++t) {
      const float gt = g[t];
      const float* __restrict sp = xs + (y + t - r) * nz;
      for (int64_t q = 0; q < nz; ++q) dp[q] += gt * sp[q];
    }
  }
  // z: each line copied between r zeros on either side (each output's taps added in tap
  // order, from zero, the taps in the outer loop so that the outputs are added to side by
  // side)
  for (int64_t y = 0; y < ny; ++y) {
    std::copy(ys + y * nz, ys + (y + 1) * nz, line + r);
    float* __restrict dp = out + y * nz;
    std::fill(dp, dp + nz, 0.0f);
    for (int64_t t = 0; t <= 2 * r; ++t) {
      const float gt = g[t];
      for (int64_t q = 0; q < nz; ++q) dp[q] += gt * line[q + t];
    }
  }
}

// K * f for fields f (C, nx, ny, nz): the taps g (2r + 1, normalised, symmetric) along x, then
// y, then z, zero beyond the grid (GuideGrid.smooth's three grouped convolutions; each output
// sums its taps in tap order, so it differs from conv3d's by float32 rounding only).
// The y and z passes stay inside one x plane, so each (channel, x plane) is made whole while
// its planes are in the cache and written out once (smooth_plane), by the AVX2 clone where
// the CPU has AVX2: on the obstacle's HR block (4 x 99 x 27 x 44) 0.60 -> 0.38 ms at two
// threads (made per plane alone, without the clone, it was no faster: the passes are bound
// by their arithmetic, not by memory). Every value is the same sum in the same order as pass
// by pass.
Tensor smooth(Tensor f, Tensor taps) {
  TORCH_CHECK(f.dim() == 4 && f.scalar_type() == torch::kFloat && f.device().is_cpu(),
              "f: (C, nx, ny, nz) float32 on the CPU");
  TORCH_CHECK(taps.dim() == 1 && taps.size(0) % 2 == 1 && taps.scalar_type() == torch::kFloat,
              "taps: an odd number of float32 values");
  taps = taps.contiguous();
  const int64_t r = taps.size(0) / 2;
  const float* g = taps.data_ptr<float>();
  const int64_t C = f.size(0), nx = f.size(1), ny = f.size(2), nz = f.size(3);
  const int64_t plane = ny * nz;
  f = f.contiguous();
  Tensor out = torch::empty_like(f);
  const float* in = f.data_ptr<float>();
  float* o = out.data_ptr<float>();
  at::parallel_for(0, C * nx, grain(3 * plane * (2 * r + 1)), [&](int64_t b, int64_t e) {
    std::vector<float> xs(plane), ys(plane), line(nz + 2 * r, 0.0f);
    for (int64_t cp = b; cp < e; ++cp)
      smooth_plane(in, o + cp * plane, xs.data(), ys.data(), line.data(), g, r, nx, ny, nz,
                   cp / nx, cp % nx);
  });
  return out;
}


// acc[0 .. C) += fields F (C planes of `cells`, shape n) at point xp by trilinear
// interpolation between the cell centres `first` + i cell (sample's arithmetic, one point)
inline void trilinear(const float* F, int64_t C, const int64_t* n, int64_t cells,
                      const float* first, float fcell, const float* xp, float* acc) {
  int64_t i0[3];
  float w1[3];
  for (int a = 0; a < 3; ++a) {
    const float u = n[a] > 1 ? (xp[a] - first[a]) / fcell : 0.0f;
    const float fl = std::floor(u);
    i0[a] = static_cast<int64_t>(fl);
    w1[a] = u - fl;
  }
  for (int dx = 0; dx < 2; ++dx) {
    const int64_t i = i0[0] + dx;
    if (i < 0 || i >= n[0]) continue;
    const float wx = dx ? w1[0] : 1.0f - w1[0];
    for (int dy = 0; dy < 2; ++dy) {
      const int64_t j = i0[1] + dy;
      if (j < 0 || j >= n[1]) continue;
      const float wy = dy ? w1[1] : 1.0f - w1[1];
      for (int dz = 0; dz < 2; ++dz) {
        const int64_t k = i0[2] + dz;
        if (k < 0 || k >= n[2]) continue;
        const float wt = (wx * wy) * (dz ? w1[2] : 1.0f - w1[2]);
        const int64_t c = (i * n[1] + j) * n[2] + k;
        for (int64_t ch = 0; ch < C; ++ch) acc[ch] += wt * F[ch * cells + c];
      }
    }
  }
}

void check_sample_inputs(const Tensor& f, const Tensor& x, const std::vector<double>& lo) {
  TORCH_CHECK(f.dim() == 4 && f.scalar_type() == torch::kFloat && f.device().is_cpu(),
              "f: (C, nx, ny, nz) float32 on the CPU");
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3 && x.scalar_type() == torch::kFloat,
              "x: (N, 3) float32");
  TORCH_CHECK(lo.size() == 3, "lo: three values");
}

// (N, C): fields f (C, nx, ny, nz) at points x (N, 3) by trilinear interpolation between the
// cell centres lo + (i + 1/2) cell, zero beyond the outermost centres' neighbours (a corner
// outside the grid adds nothing): GuideGrid.sample's grid_sample (align_corners, zeros),
// float32 rounding apart.
Tensor sample(Tensor f, Tensor x, std::vector<double> lo, double cell) {
  check_sample_inputs(f, x, lo);
  f = f.contiguous();
  x = x.contiguous();
  const int64_t C = f.size(0), N = x.size(0), n[3] = {f.size(1), f.size(2), f.size(3)};
  const int64_t cells = n[0] * n[1] * n[2];
  Tensor out = torch::zeros({N, C}, f.options());
  float* o = out.data_ptr<float>();
  const float* F = f.data_ptr<float>();
  const float* X = x.data_ptr<float>();
  const float fcell = static_cast<float>(cell);
  float first[3];
  for (int a = 0; a < 3; ++a) first[a] = static_cast<float>(lo[a] + 0.5 * cell);
  at::parallel_for(0, N, grain(8 * C), [&](int64_t b, int64_t e) {
    for (int64_t p = b; p < e; ++p) trilinear(F, C, n, cells, first, fcell, X + 3 * p, o + p * C);
  });
  return out;
}

// An update's velocity change applied (Guide.update): with d = sample(f, x) for the fields
// (dv_x, dv_y, dv_z, S), returns (v + d[:, :3], the count of d[:, 3] > 0, max |d[:, :3]|^2)
// for float32 v (N, 3): the same float32 values as the tensor operations (|d|^2 as
// (dx^2 + dy^2) + dz^2, magnitude's sum; the maximum NaN if any is, 0 for no points). The
// caller takes the square root by torch's sqrt, as magnitude does (torch's vectorised float32
// sqrt is not always the correctly rounded one).
std::tuple<Tensor, int64_t, double> sample_apply(Tensor f, Tensor x, Tensor v,
                                                 std::vector<double> lo, double cell) {
  check_sample_inputs(f, x, lo);
  TORCH_CHECK(f.size(0) == 4, "f: (4, nx, ny, nz): the velocity change, then S");
  TORCH_CHECK(v.sizes() == x.sizes() && v.scalar_type() == torch::kFloat, "v: (N, 3) float32");
  f = f.contiguous();
  x = x.contiguous();
  v = v.contiguous();
  const int64_t N = x.size(0), n[3] = {f.size(1), f.size(2), f.size(3)};
  const int64_t cells = n[0] * n[1] * n[2];
  Tensor out = torch::empty_like(v);
  float* o = out.data_ptr<float>();
  const float* F = f.data_ptr<float>();
  const float* X = x.data_ptr<float>();
  const float* V = v.data_ptr<float>();
  const float fcell = static_cast<float>(cell);
  float first[3];
  for (int a = 0; a < 3; ++a) first[a] = static_cast<float>(lo[a] + 0.5 * cell);
  // per chunk of particles: the count in range, the largest |dv|^2, whether one was NaN
  struct Tally {
    int64_t count = 0;
    float top = 0.0f;
    bool nan = false;
    void add(const Tally& t) {
      count += t.count;
      top = t.top > top ? t.top : top;
      nan = nan || t.nan;
    }
  };
  const int64_t chunk = 4096, chunks = (N + chunk - 1) / chunk;
  std::vector<Tally> tallies(chunks);
  at::parallel_for(0, chunks, 1, [&](int64_t cb, int64_t ce) {
    for (int64_t q = cb; q < ce; ++q) {
      Tally& t = tallies[q];
      for (int64_t p = q * chunk; p < std::min(N, (q + 1) * chunk); ++p) {
        float d[4] = {0.0f, 0.0f, 0.0f, 0.0f};
        trilinear(F, 4, n, cells, first, fcell, X + 3 * p, d);
        for (int a = 0; a < 3; ++a) o[3 * p + a] = V[3 * p + a] + d[a];
        const float m = (d[0] * d[0] + d[1] * d[1]) + d[2] * d[2];
        t.add({d[3] > 0.0f, m, std::isnan(m)});
      }
    }
  });
  Tally total;
  for (const Tally& t : tallies) total.add(t);
  return {out, total.count, total.nan ? std::nan("") : static_cast<double>(total.top)};
}

// (2, nx, ny, nz) float32: W and S of the match points (x (K, 3), radius (K), weight (K), all
// float32) on the cell-centred grid (guide_grid.region_weights: for every point, over the cells
// whose float32 centre lies within its radius, the smoothstep of (R - r) / min(R / 2, cell)
// times its weight, the largest over the points; in float64, as the torch body). One pass over
// each point's box of cells instead of a radius search with Gaussian weights.
Tensor region_weights(Tensor x, Tensor radius, Tensor weight, std::vector<double> lo,
                      double cell, std::vector<int64_t> shape) {
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3 && radius.numel() == x.size(0) &&
              weight.numel() == x.size(0), "x: (K, 3), radius and weight: (K,)");
  TORCH_CHECK(x.scalar_type() == torch::kFloat && radius.scalar_type() == torch::kFloat &&
              weight.scalar_type() == torch::kFloat, "float32");
  TORCH_CHECK(lo.size() == 3 && shape.size() == 3, "lo and shape: three values");
  x = x.contiguous();
  radius = radius.contiguous();
  weight = weight.contiguous();
  const int64_t K = x.size(0), cells = shape[0] * shape[1] * shape[2];
  std::vector<double> W(cells, 0.0), S(cells, 0.0);
  const float *X = x.data_ptr<float>(), *R = radius.data_ptr<float>();
  const float* M = weight.data_ptr<float>();
  // the float32 cell centres along each axis, as GuideGrid.centres rounds them
  std::vector<double> centre[3];
  for (int a = 0; a < 3; ++a)
    for (int64_t i = 0; i < shape[a]; ++i)
      centre[a].push_back(static_cast<float>(lo[a] + (static_cast<double>(i) + 0.5) * cell));
  for (int64_t k = 0; k < K; ++k) {
    const double rk = R[k], wk = M[k], band = std::min(rk * 0.5, cell);
    int64_t first[3], last[3];
    for (int a = 0; a < 3; ++a) {
      const double c = X[3 * k + a];
      first[a] = std::max<int64_t>(0, static_cast<int64_t>(std::floor((c - rk - lo[a]) / cell
                                                                        - 0.5)));
      last[a] = std::min<int64_t>(shape[a] - 1,
                                  static_cast<int64_t>(std::ceil((c + rk - lo[a]) / cell - 0.5)));
    }
    for (int64_t i = first[0]; i <= last[0]; ++i)
      for (int64_t j = first[1]; j <= last[1]; ++j)
        for (int64_t l = first[2]; l <= last[2]; ++l) {
          const double dx = centre[0][i] - static_cast<double>(X[3 * k]);
          const double dy = centre[1][j] - static_cast<double>(X[3 * k + 1]);
          const double dz = centre[2][l] - static_cast<double>(X[3 * k + 2]);
          const double d2 = (dx * dx + dy * dy) + dz * dz;
          if (!(d2 < rk * rk)) continue;
          double b = std::min(std::max((rk - std::sqrt(d2)) / band, 0.0), 1.0);
          b = b * b * (3.0 - 2.0 * b);
          const int64_t c = (i * shape[1] + j) * shape[2] + l;
          W[c] = std::max(W[c], b * wk);
          S[c] = std::max(S[c], wk > 0 ? b : 0.0);
        }
  }
  Tensor out = torch::empty({2, shape[0], shape[1], shape[2]}, torch::kFloat);
  float* o = out.data_ptr<float>();
  for (int64_t c = 0; c < cells; ++c) {
    o[c] = static_cast<float>(W[c]);
    o[cells + c] = static_cast<float>(S[c]);
  }
  return out;
}

}  // namespace
