// Native CPU kernels of guided matching's grid (nodes/control/guide_solve.py,
// nodes/control/guide_grid.py): the screened Poisson solve by Jacobi-preconditioned
// conjugate gradients, the whole loop in one call, the particles' deposit on the grid, the
// fields' separable Gaussian smoothing and their trilinear sampling at the particles, the
// correction's per-cell terms before and after the solve (over blocks: the cells where each
// run's fluid is), and the /guide record's packing and decoding.
// Every kernel splits its cells, planes, fixed blocks of cells or particles over torch's
// threads so that each output comes from its own inputs: the deposit its particles in two
// fixed halves, the sums per plane or per fixed block added in order afterwards. The result
// is the same at any thread count.
//
// The torch path runs each CG iteration as about 25 small tensor operations and three host
// reads on a grid of some 30 000 cells; here one iteration is three fused passes. The
// arithmetic follows the torch body: float32 fields, float64 dot products (of float32
// products), the same operator -div(a grad psi) + (a / L^2) psi with face mobilities the mean
// of the two cells' a and Neumann faces at the grid's edge, the same stopping rule
// (|r| / |b| <= tolerance, checked after each update). The sums' order is fixed, so the
// result is deterministic; it differs from the torch path's by float32 rounding only
// (tests/test_native_guide.py).
#include <ATen/Parallel.h>
#include <torch/extension.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cstdint>
#include <string>
#include <cmath>
#include <vector>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#endif

namespace {

using torch::Tensor;

// at::parallel_for's grain for items of ``cost`` operations each: about 32 000 operations a
// chunk, so a small grid runs on one thread and a large one is split (the kernels that use it
// write each output from its own inputs only: the result is the same at any thread count)
int64_t grain(int64_t cost) { return std::max<int64_t>(1, 32768 / std::max<int64_t>(1, cost)); }

// A = -div(a grad) + a / L^2 on the cells, in gather form: (A p)_c = kappa_c p_c +
// sum over the six faces of c of w_face (p_c - p_neighbour), w = a_face / h^2 and 0 where the
// face is the grid's edge (Neumann). The coefficient of each cell's upper face along each
// axis is stored (the lower face's is the neighbour's upper one), and the coefficient arrays
// and the vectors are padded by one x-slab of zeros on each side, so the loop has no branches.
struct Operator {
  int64_t n, sx, sy;
  std::vector<float> kappa, diag, wx, wy, wz;   // wx, wy, wz: n cells between two pads

  Operator(const float* a, int64_t nx, int64_t ny, int64_t nz, double cell, double length)
      : n(nx * ny * nz), sx(ny * nz), sy(nz), kappa(n), diag(n), wx(n + 2 * sx, 0.f),
        wy(n + 2 * sx, 0.f), wz(n + 2 * sx, 0.f) {
    const float inv_l2 = static_cast<float>(1.0 / (length * length));
    const float h2 = static_cast<float>(cell * cell);
    float *X = wx.data() + sx, *Y = wy.data() + sx, *Z = wz.data() + sx;
    for (int64_t i = 0; i < nx; ++i)
      for (int64_t j = 0; j < ny; ++j)
        for (int64_t k = 0; k < nz; ++k) {
          const int64_t c = i * sx + j * sy + k;
          kappa[c] = a[c] * inv_l2;
          if (i + 1 < nx) X[c] = (0.5f * (a[c + sx] + a[c])) / h2;
          if (j + 1 < ny) Y[c] = (0.5f * (a[c + sy] + a[c])) / h2;
          if (k + 1 < nz) Z[c] = (0.5f * (a[c + 1] + a[c])) / h2;
        }
    for (int64_t c = 0; c < n; ++c)
      diag[c] = kappa[c] + ((X[c] + X[c - sx]) + (Y[c] + Y[c - sy])) + (Z[c] + Z[c - 1]);
  }

  int64_t pad() const { return sx; }

  // out = A p over cells [b, e); p points into a buffer with pad() zeros before and after
  // its n cells
  void apply(const float* __restrict p, float* __restrict out, int64_t b, int64_t e) const {
    const float *kp = kappa.data(), *X = wx.data() + sx, *Y = wy.data() + sx,
                *Z = wz.data() + sx;
    const int64_t Sx = sx, Sy = sy;
    for (int64_t c = b; c < e; ++c) {
      const float pc = p[c];
      out[c] = kp[c] * pc + ((X[c] * (pc - p[c + Sx]) + X[c - Sx] * (pc - p[c - Sx]))
                             + (Y[c] * (pc - p[c + Sy]) + Y[c - Sy] * (pc - p[c - Sy]))
                             + (Z[c] * (pc - p[c + 1]) + Z[c - 1] * (pc - p[c - 1])));
    }
  }
};

// sum of u w (float32 products) in float64 over [b, e), four partial sums in a fixed order
double dot(const float* u, const float* w, int64_t b, int64_t e) {
  double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
  int64_t c = b;
  for (; c + 4 <= e; c += 4) {
    s0 += static_cast<double>(u[c] * w[c]);
    s1 += static_cast<double>(u[c + 1] * w[c + 1]);
    s2 += static_cast<double>(u[c + 2] * w[c + 2]);
    s3 += static_cast<double>(u[c + 3] * w[c + 3]);
  }
  for (; c < e; ++c) s0 += static_cast<double>(u[c] * w[c]);
  return (s0 + s1) + (s2 + s3);
}

// The cells in fixed blocks: each pass of the solve runs its blocks on torch's threads and
// its sums per block, added in block order, so the result is the same at any thread count.
constexpr int64_t SOLVE_BLOCK = 8192;

template <int K, typename F>
std::array<double, K> blocked(int64_t n, F&& body) {
  const int64_t blocks = (n + SOLVE_BLOCK - 1) / SOLVE_BLOCK;
  std::vector<std::array<double, K>> part(blocks);
  at::parallel_for(0, blocks, 1, [&](int64_t bb, int64_t be) {
    for (int64_t q = bb; q < be; ++q)
      part[q] = body(q * SOLVE_BLOCK, std::min(n, (q + 1) * SOLVE_BLOCK));
  });
  std::array<double, K> total{};
  for (const auto& s : part)
    for (int k = 0; k < K; ++k) total[k] += s[k];
  return total;
}

// (psi, iterations, residual |r| / |b|) for div(a grad psi) - (a / length^2) psi = rhs.
// Three passes an iteration: A p with p.Ap; x and r updated with r.r, z = r / diag and r.z;
// p updated.
std::tuple<Tensor, int64_t, double> screened_poisson(Tensor a, Tensor rhs, double cell,
                                                     double length, double tolerance,
                                                     int64_t max_iterations) {
  TORCH_CHECK(a.dim() == 3 && a.sizes() == rhs.sizes(), "a and rhs: the same (nx, ny, nz)");
  TORCH_CHECK(a.scalar_type() == torch::kFloat && rhs.scalar_type() == torch::kFloat,
              "float32 fields");
  TORCH_CHECK(a.device().is_cpu() && rhs.device().is_cpu(), "CPU tensors");
  a = a.contiguous();
  rhs = rhs.contiguous();
  const int64_t nx = a.size(0), ny = a.size(1), nz = a.size(2);
  const Operator A(a.data_ptr<float>(), nx, ny, nz, cell, length);
  const int64_t n = A.n;
  Tensor psi = torch::zeros_like(a);
  float* __restrict x = psi.data_ptr<float>();
  const float* __restrict f = rhs.data_ptr<float>();
  std::vector<float> rv(n), zv(n), pbuf(n + 2 * A.pad(), 0.f), apv(n);
  float* __restrict r = rv.data();
  float* __restrict z = zv.data();
  float* __restrict ap = apv.data();
  float* __restrict p = pbuf.data() + A.pad();
  const float* __restrict diag = A.diag.data();
  const auto start = blocked<2>(n, [=](int64_t b, int64_t e) {
    for (int64_t c = b; c < e; ++c) {
      r[c] = -f[c];
      z[c] = r[c] / diag[c];
      p[c] = z[c];
    }
    return std::array<double, 2>{dot(r, r, b, e), dot(r, z, b, e)};
  });
  const double bnorm = std::sqrt(start[0]);
  if (bnorm == 0.0) return {psi, 0, 0.0};
  double rz = start[1];
  int64_t it = 0;
  double res = 1.0;
  while (it < max_iterations) {
    const double pap = blocked<1>(n, [&A, p, ap](int64_t b, int64_t e) {
      A.apply(p, ap, b, e);
      return std::array<double, 1>{dot(p, ap, b, e)};
    })[0];
    const float alpha = static_cast<float>(rz / pap);
    const auto sums = blocked<2>(n, [=](int64_t b, int64_t e) {
      for (int64_t c = b; c < e; ++c) {
        x[c] += alpha * p[c];
        r[c] -= alpha * ap[c];
      }
      for (int64_t c = b; c < e; ++c) z[c] = r[c] / diag[c];
      return std::array<double, 2>{dot(r, r, b, e), dot(r, z, b, e)};
    });
    ++it;
    res = std::sqrt(sums[0]) / bnorm;
    if (res <= tolerance) break;
    const float beta = static_cast<float>(sums[1] / rz);
    blocked<0>(n, [=](int64_t b, int64_t e) {
      for (int64_t c = b; c < e; ++c) p[c] = z[c] + beta * p[c];
      return std::array<double, 0>{};
    });
    rz = sums[1];
  }
  return {psi, it, res};
}

// (4, nx, ny, nz): phi and M of particles deposited as cubes of side w cells by their exact
// overlaps with the cells (GuideGrid.deposit's float32 operations in its order: per particle,
// its K^3 cells in C order, so every cell's sum is the torch path's index_add_ order; the two
// halves of the particles on two threads, their grids added). x: (N, 3)
// float32, already clamped inside the walls; lo: the grid's corner; v: (N, 3) float32.
// `box` (empty: the whole grid): (i0, j0, k0, n0, n1, n2), the grid's cells i0 .. i0 + n0 - 1
// (and so on) that every particle's cube lies in; the result is then those cells alone,
// (4, n0, n1, n2), the same values (the same arithmetic in grid coordinates; the adds of a
// zero weight, which the whole grid puts on its edge cells, go to the box's edge cells: the
// box lies in the grid, so clamping to it clamps to the grid too).
Tensor deposit(Tensor x, Tensor v, std::vector<double> lo, double cell, double w,
               std::vector<int64_t> shape, std::vector<int64_t> box) {
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3 && v.sizes() == x.sizes(), "x, v: (N, 3)");
  TORCH_CHECK(x.scalar_type() == torch::kFloat && v.scalar_type() == torch::kFloat, "float32");
  TORCH_CHECK(lo.size() == 3 && shape.size() == 3, "lo and shape: three values");
  if (box.empty()) box = {0, 0, 0, shape[0], shape[1], shape[2]};
  TORCH_CHECK(box.size() == 6, "box: (i0, j0, k0, n0, n1, n2)");
  for (int a = 0; a < 3; ++a)
    TORCH_CHECK(box[a] >= 0 && box[3 + a] >= 1 && box[a] + box[3 + a] <= shape[a],
                "box: cells outside the grid");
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
  std::vector<float> ov(3 * K);
  std::vector<int64_t> id(3 * K);
  for (int64_t p = bounds[half]; p < bounds[half + 1]; ++p) {
    for (int a = 0; a < 3; ++a) {
      const float u = (X[3 * p + a] - flo[a]) / fcell - half_w;
      const float first = std::floor(u);
      for (int k = 0; k < K; ++k) {
        const float c = first + static_cast<float>(k);
        float ol = std::min(u + fw, c + 1.0f) - std::max(u, c);
        ol = ol > 0.0f ? ol : 0.0f;
        const int64_t i = static_cast<int64_t>(c);
        const bool inside = i >= 0 && i < shape[a];
        ov[a * K + k] = ol * (inside ? 1.0f : 0.0f);
        id[a * K + k] = std::min(std::max<int64_t>(i, b_lo[a]), b_hi[a]) - b_lo[a];
      }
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
  });
  float* O = half_grids[0];
  const float* S2 = half_grids[1];
  at::parallel_for(0, 4 * cells, 16384, [&](int64_t b, int64_t e) {
    for (int64_t q = b; q < e; ++q) O[q] += S2[q];
  });
  return out;
}

// K * f for fields f (C, nx, ny, nz): the taps g (2r + 1, normalised, symmetric) along x, then
// y, then z, zero beyond the grid (GuideGrid.smooth's three grouped convolutions; each output
// sums its taps in tap order, so it differs from conv3d's by float32 rounding only).
Tensor smooth(Tensor f, Tensor taps) {
  TORCH_CHECK(f.dim() == 4 && f.scalar_type() == torch::kFloat && f.device().is_cpu(),
              "f: (C, nx, ny, nz) float32 on the CPU");
  TORCH_CHECK(taps.dim() == 1 && taps.size(0) % 2 == 1 && taps.scalar_type() == torch::kFloat,
              "taps: an odd number of float32 values");
  taps = taps.contiguous();
  const int64_t r = taps.size(0) / 2;
  const float* g = taps.data_ptr<float>();
  const int64_t C = f.size(0), n[3] = {f.size(1), f.size(2), f.size(3)};
  f = f.contiguous();
  // x: f -> a, y: a -> b, z: b -> a (the input is never written)
  Tensor a = torch::empty_like(f), b = torch::empty_like(f);
  const float* passes_in[3] = {f.data_ptr<float>(), a.data_ptr<float>(), b.data_ptr<float>()};
  float* passes_out[3] = {a.data_ptr<float>(), b.data_ptr<float>(), a.data_ptr<float>()};
  for (int axis = 0; axis < 3; ++axis) {
    const float* in = passes_in[axis];
    float* out = passes_out[axis];
    const int64_t len = n[axis];
    if (axis < 2) {
      // out[o, p, :] = sum_t g[t] in[o, p + t - r, :], the inner rows contiguous
      const int64_t inner = axis == 0 ? n[1] * n[2] : n[2];
      const int64_t outer = axis == 0 ? C : C * n[0];
      at::parallel_for(0, outer * len, grain(inner * (2 * r + 1)), [&](int64_t b, int64_t e) {
        for (int64_t row = b; row < e; ++row) {
          const int64_t o = row / len, p = row % len;
          float* __restrict dp = out + (o * len + p) * inner;
          std::fill(dp, dp + inner, 0.0f);
          const int64_t t0 = std::max<int64_t>(0, r - p);
          const int64_t t1 = std::min<int64_t>(2 * r, r + (len - 1 - p));
          for (int64_t t = t0; t <= t1; ++t) {
            const float gt = g[t];
            const float* __restrict sp = in + (o * len + p + t - r) * inner;
            for (int64_t q = 0; q < inner; ++q) dp[q] += gt * sp[q];
          }
        }
      });
    } else {
      // each z line copied between r zeros on either side
      const int64_t lines = C * n[0] * n[1];
      // (each output's taps added in tap order, from zero: a sum per output, the taps in the
      // outer loop so that the outputs are added to side by side)
      at::parallel_for(0, lines, grain(len * (2 * r + 1)), [&](int64_t b, int64_t e) {
        std::vector<float> line(len + 2 * r, 0.0f);
        for (int64_t l = b; l < e; ++l) {
          std::copy(in + l * len, in + (l + 1) * len, line.begin() + r);
          float* __restrict dp = out + l * len;
          const float* __restrict lp = line.data();
          std::fill(dp, dp + len, 0.0f);
          for (int64_t t = 0; t <= 2 * r; ++t) {
            const float gt = g[t];
            for (int64_t p = 0; p < len; ++p) dp[p] += gt * lp[p + t];
          }
        }
      });
    }
  }
  return a;
}

// (N, C): fields f (C, nx, ny, nz) at points x (N, 3) by trilinear interpolation between the
// cell centres lo + (i + 1/2) cell, zero beyond the outermost centres' neighbours (a corner
// outside the grid adds nothing): GuideGrid.sample's grid_sample (align_corners, zeros),
// float32 rounding apart.
Tensor sample(Tensor f, Tensor x, std::vector<double> lo, double cell) {
  TORCH_CHECK(f.dim() == 4 && f.scalar_type() == torch::kFloat && f.device().is_cpu(),
              "f: (C, nx, ny, nz) float32 on the CPU");
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3 && x.scalar_type() == torch::kFloat,
              "x: (N, 3) float32");
  TORCH_CHECK(lo.size() == 3, "lo: three values");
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
  for (int64_t p = b; p < e; ++p) {
    int64_t i0[3];
    float w1[3];
    for (int a = 0; a < 3; ++a) {
      const float u = n[a] > 1 ? (X[3 * p + a] - first[a]) / fcell : 0.0f;
      const float fl = std::floor(u);
      i0[a] = static_cast<int64_t>(fl);
      w1[a] = u - fl;
    }
    float* op = o + p * C;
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
          for (int64_t ch = 0; ch < C; ++ch) op[ch] += wt * F[ch * cells + c];
        }
      }
    }
  }
  });
  return out;
}

// 1 / phi where phi >= floor, else 0: a cell's low-pass velocity u = M / phi
// (guide_solve.low_pass_velocity) is then M times it, each component (one division a cell,
// not three: float32 rounding apart from the torch body's quotient)
inline float inverse_phi(float phi, float floor) {
  const float inv = 1.0f / (phi >= floor ? phi : 1.0f);   // no division by a small phi: the
  return phi >= floor ? inv : 0.0f;                       // loops that call it vectorise
}

// Cells [lo, hi) per axis of a grid: the box a block of fields covers, or the cells outside
// which a field is zero.
struct Box {
  int64_t lo[3], hi[3];
  bool holds(int64_t i, int64_t j, int64_t k) const {
    return lo[0] <= i && i < hi[0] && lo[1] <= j && j < hi[1] && lo[2] <= k && k < hi[2];
  }
  int64_t size(int a) const { return hi[a] - lo[a]; }
};

// the box of a block (C, n0, n1, n2) starting at cell ``start`` (three values) of a grid
// (nx, ny, nz), checked to lie in it
Box block_box(const Tensor& block, const std::vector<int64_t>& start, const int64_t* n) {
  TORCH_CHECK(start.size() == 3, "start: three values");
  Box b{};
  for (int a = 0; a < 3; ++a) {
    b.lo[a] = start[a];
    b.hi[a] = start[a] + block.size(a + 1);
    TORCH_CHECK(0 <= b.lo[a] && b.hi[a] <= n[a], "block: cells outside the grid");
  }
  return b;
}

// the smallest box holding two blocks' boxes, ``count`` their cells (a block of none holds
// nothing: it is left out; two such: an empty box)
Box hull_of(const Box& a, int64_t a_count, const Box& b, int64_t b_count) {
  if (a_count == 0) return b_count == 0 ? Box{} : b;
  if (b_count == 0) return a;
  Box h{};
  for (int k = 0; k < 3; ++k) {
    h.lo[k] = std::min(a.lo[k], b.lo[k]);
    h.hi[k] = std::max(a.hi[k], b.hi[k]);
  }
  return h;
}

// A block's four fields (phi, then M) at grid cells, zero outside the block.
struct BlockView {
  const float* data;
  Box box;
  int64_t s1, s2, cells;   // the block's sizes along y and z, its cells per field

  BlockView(const Tensor& block, const Box& b)
      : data(block.data_ptr<float>()), box(b), s1(block.size(2)), s2(block.size(3)),
        cells(block.size(1) * block.size(2) * block.size(3)) {}
};

// One z row of a block's four fields at grid (i, j), zero-padded to the grid's nz cells: the
// values the block holds there, 0 elsewhere (so that the per-cell passes below read plain
// arrays).
void load_row(const BlockView& B, int64_t i, int64_t j, int64_t nz, float* row) {
  std::fill(row, row + 4 * nz, 0.0f);
  const Box& b = B.box;
  if (i < b.lo[0] || i >= b.hi[0] || j < b.lo[1] || j >= b.hi[1] || b.size(2) <= 0) return;
  const int64_t q = ((i - b.lo[0]) * B.s1 + (j - b.lo[1])) * B.s2;
  for (int ch = 0; ch < 4; ++ch)
    std::copy(B.data + ch * B.cells + q, B.data + ch * B.cells + q + B.s2,
              row + ch * nz + b.lo[2]);
}

// The per-fine-cell terms of guide_sources over z cells [z0, z1) of one row: l, h the
// preview's and the HR run's four fields (each a row of nz), w the region's weights; out a,
// W e rate_x, |W e|, W phi_LR, W chi phi_HR, W chi phi_HR |u_LR - u_HR|.
void source_terms(const float* __restrict l, const float* __restrict h,
                  const float* __restrict w, float* __restrict a, float* __restrict r,
                  float* __restrict t0, float* __restrict t1, float* __restrict t2,
                  float* __restrict t3, int64_t z0, int64_t z1, int64_t nz, float fa,
                  float rate, float inv_chi, float fl) {
  for (int64_t k = z0; k < z1; ++k) {
    const float pl = l[k], ph = h[k], wc = w[k];
    a[k] = std::max(0.5f * (ph + pl), fa);
    const float we = wc * (ph - pl);
    r[k] = we * rate;
    t0[k] = std::fabs(we);
    t1[k] = wc * pl;
    const float chi = std::min(std::max(pl * inv_chi, 0.0f), 1.0f);
    const float wv = (wc * chi) * ph;
    const float il = inverse_phi(pl, fl), ih = inverse_phi(ph, fl);
    float du2 = 0.0f;
    for (int k3 = 0; k3 < 3; ++k3) {
      const float du = l[(k3 + 1) * nz + k] * il - h[(k3 + 1) * nz + k] * ih;
      du2 += du * du;
    }
    t2[k] = wv;
    t3[k] = wv * std::sqrt(du2);
  }
}

// The position term's data of one update (guide_solve.guide_correction), on the solve's grid:
// per fine cell the mobility a = max((phi_HR + phi_LR) / 2, a_floor) and the source
// W e rate_x with e = phi_HR - phi_LR, averaged over each coarse cell of ``factor``^3 fine
// cells (a last, partial one over the fine cells it holds: avg_pool3d with ceil_mode; factor 1
// is the fine grid itself), and the sums of the update's log over the fine cells: sum |W e|,
// sum W phi_LR, sum W chi phi_HR and sum W chi phi_HR |u_LR - u_HR| (float64; per coarse x
// plane, then over the planes in order: the same at any thread count). lr, hr: (4, ...)
// blocks, the preview's and the HR fields over the cells from ``lr_start``, ``hr_start``
// (zero elsewhere); w: the region's weights (nx, ny, nz); all float32. Outside the box holding
// both blocks (the work box) a fine cell has a = a_floor and no source, and a coarse cell
// wholly outside it is not visited.
// Each coarse x plane first computes its fine cells' terms row by row over plain arrays (the
// loop the compiler vectorises), then adds them per coarse cell and into the plane's sums in
// the order of the fine cells within each coarse cell.
std::tuple<Tensor, Tensor, std::vector<double>> guide_sources(
    Tensor lr, std::vector<int64_t> lr_start, Tensor hr, std::vector<int64_t> hr_start, Tensor w,
    int64_t factor, double rate_x, double a_floor, double phi_floor, double chi_full) {
  TORCH_CHECK(lr.dim() == 4 && lr.size(0) == 4 && hr.dim() == 4 && hr.size(0) == 4,
              "lr, hr: (4, n0, n1, n2)");
  TORCH_CHECK(w.dim() == 3, "w: (nx, ny, nz)");
  TORCH_CHECK(lr.scalar_type() == torch::kFloat && hr.scalar_type() == torch::kFloat &&
              w.scalar_type() == torch::kFloat, "float32 fields");
  TORCH_CHECK(factor >= 1, "factor: at least 1");
  lr = lr.contiguous();
  hr = hr.contiguous();
  w = w.contiguous();
  const int64_t n[3] = {w.size(0), w.size(1), w.size(2)};
  const Box lb = block_box(lr, lr_start, n), hb = block_box(hr, hr_start, n);
  const int64_t hcells = hr.size(1) * hr.size(2) * hr.size(3);
  const int64_t lcells = lr.size(1) * lr.size(2) * lr.size(3);
  const Box wb = hull_of(lb, lcells, hb, hcells);
  int64_t m[3];
  for (int a = 0; a < 3; ++a) m[a] = (n[a] + factor - 1) / factor;
  Tensor a = torch::empty({m[0], m[1], m[2]}, w.options()), rhs = torch::empty_like(a);
  const BlockView LV(lr, lb), HV(hr, hb);
  const float* W = w.data_ptr<float>();
  float *A = a.data_ptr<float>(), *R = rhs.data_ptr<float>();
  const float fa = static_cast<float>(a_floor), fl = static_cast<float>(phi_floor);
  const float inv_chi = static_cast<float>(1.0 / chi_full), rate = static_cast<float>(rate_x);
  std::vector<std::array<double, 4>> plane_sums(m[0], {0.0, 0.0, 0.0, 0.0});
  // the coarse x planes wholly outside the work box hold the floor and no source; the threads
  // share the others
  const int64_t first = std::min(wb.lo[0] / factor, m[0]);
  const int64_t last = std::max(first, std::min((wb.hi[0] + factor - 1) / factor, m[0]));
  const int64_t plane = m[1] * m[2];
  std::fill(A, A + first * plane, fa);
  std::fill(R, R + first * plane, 0.0f);
  std::fill(A + last * plane, A + m[0] * plane, fa);
  std::fill(R + last * plane, R + m[0] * plane, 0.0f);
  const int64_t nz = n[2], slab = factor * n[1] * nz;
  // the work box's z cells (none when it is empty)
  const int64_t z0 = std::min(wb.lo[2], nz), z1 = std::max(z0, std::min(wb.hi[2], nz));
  at::parallel_for(first, last, grain(12 * plane * factor * factor * factor),
                   [&](int64_t pb, int64_t pe) {
  // a fine slab's terms: a, W e rate_x, |W e|, W phi_LR, W chi phi_HR, W chi phi_HR |du|
  std::vector<float> ta(slab), tr(slab), t0(slab), t1(slab), t2(slab), t3(slab);
  std::vector<float> hrow(4 * nz), lrow(4 * nz);
  for (int64_t I = pb; I < pe; ++I) {
    std::array<double, 4>& s = plane_sums[I];
    const int64_t i0 = I * factor, i1 = std::min(i0 + factor, n[0]);
    for (int64_t i = i0; i < i1; ++i)
      for (int64_t j = 0; j < n[1]; ++j) {
        const int64_t r0 = ((i - i0) * n[1] + j) * nz;
        float* __restrict pa = ta.data() + r0;
        float* __restrict pr = tr.data() + r0;
        float* __restrict p0 = t0.data() + r0;
        float* __restrict p1 = t1.data() + r0;
        float* __restrict p2 = t2.data() + r0;
        float* __restrict p3 = t3.data() + r0;
        std::fill(pa, pa + nz, fa);
        std::fill(pr, pr + nz, 0.0f);
        std::fill(p0, p0 + nz, 0.0f);
        std::fill(p1, p1 + nz, 0.0f);
        std::fill(p2, p2 + nz, 0.0f);
        std::fill(p3, p3 + nz, 0.0f);
        if (i < wb.lo[0] || i >= wb.hi[0] || j < wb.lo[1] || j >= wb.hi[1]) continue;
        load_row(HV, i, j, nz, hrow.data());
        load_row(LV, i, j, nz, lrow.data());
        source_terms(lrow.data(), hrow.data(), W + (i * n[1] + j) * nz, pa, pr, p0, p1, p2, p3,
                     z0, z1, nz, fa, rate, inv_chi, fl);
      }
    for (int64_t J = 0; J < m[1]; ++J)
      for (int64_t K = 0; K < m[2]; ++K) {
        const int64_t j0 = J * factor, j1 = std::min(j0 + factor, n[1]);
        const int64_t k0 = K * factor, k1 = std::min(k0 + factor, n[2]);
        const int64_t coarse = (I * m[1] + J) * m[2] + K;
        const bool touched = i0 < wb.hi[0] && wb.lo[0] < i1 && j0 < wb.hi[1] &&
                             wb.lo[1] < j1 && k0 < wb.hi[2] && wb.lo[2] < k1;
        if (!touched) {
          A[coarse] = fa;
          R[coarse] = 0.0f;
          continue;
        }
        float sum_a = 0.0f, sum_r = 0.0f;
        for (int64_t i = i0; i < i1; ++i)
          for (int64_t j = j0; j < j1; ++j)
            for (int64_t k = k0; k < k1; ++k) {
              const int64_t f = ((i - i0) * n[1] + j) * nz + k;
              sum_a += ta[f];
              if (!wb.holds(i, j, k)) continue;
              sum_r += tr[f];
              s[0] += t0[f];
              s[1] += static_cast<double>(t1[f]);
              s[2] += t2[f];
              s[3] += static_cast<double>(t3[f]);
            }
        const float count = static_cast<float>((i1 - i0) * (j1 - j0) * (k1 - k0));
        A[coarse] = sum_a / count;
        R[coarse] = sum_r / count;
      }
  }
  });
  std::vector<double> sums(4, 0.0);
  for (const auto& s : plane_sums)
    for (int q = 0; q < 4; ++q) sums[q] += s[q];
  return {a, rhs, sums};
}

// Trilinear interpolation of a coarse cell field to the fine cells of ``factor`` times
// smaller cells, along one axis: F.interpolate's rule (align_corners False): the source
// coordinate max((d + 1/2) / factor - 1/2, 0), its floor and the next cell (the last one
// repeated at the far edge), the weight of the next the fraction.
struct Taps1 {
  std::vector<int64_t> i0, i1;
  std::vector<float> w1;
  Taps1(int64_t lo, int64_t hi, int64_t factor, int64_t coarse) {
    const float scale = 1.0f / static_cast<float>(factor);
    for (int64_t d = lo; d < hi; ++d) {
      float src = scale * (static_cast<float>(d) + 0.5f) - 0.5f;
      src = src < 0.0f ? 0.0f : src;
      const int64_t a = static_cast<int64_t>(src);
      i0.push_back(a);
      i1.push_back(a < coarse - 1 ? a + 1 : a);
      w1.push_back(src - static_cast<float>(a));
    }
  }
};

// d psi / d axis at cell c by torch.gradient's rule: central differences inside, one-sided
// at the grid's faces, 0 along an axis of one cell
inline float gradient_at(const float* psi, int64_t c, int64_t i, int64_t len, int64_t stride,
                         float cell) {
  if (len < 2) return 0.0f;
  if (i == 0) return (psi[c + stride] - psi[c]) / cell;
  if (i == len - 1) return (psi[c] - psi[c - stride]) / cell;
  return (psi[c + stride] - psi[c - stride]) / (2.0f * cell);
}

// d psi / d axis over a row of cells from the rows of psi before (lo) and after (hi) them
// along the axis: (hi - lo) / span, span the cell (one-sided, at the grid's faces) or twice it
// (central), as torch.gradient
void gradient_across(const float* __restrict lo, const float* __restrict hi, float* __restrict g,
                     int64_t len, float span) {
  for (int64_t k = 0; k < len; ++k) g[k] = (hi[k] - lo[k]) / span;
}

// The velocity change over one row of hr's block (guide_velocity): g0, g1, g2 the gradient of
// psi (0 without the position term), clamped here to ``fmax``; l the preview's four fields at
// the row's cells (rows of ``lstride``), h the HR run's (rows of ``hstride``), w and s the
// region's W and S; out d (rows of ``hstride``: dv, then S) and gs = |g| S.
void velocity_row(float* __restrict g0, float* __restrict g1, float* __restrict g2,
                  const float* __restrict l, int64_t lstride, const float* __restrict h,
                  int64_t hstride, const float* __restrict w, const float* __restrict s,
                  float* __restrict d, float* __restrict gs, int64_t len, float fb, float fmax,
                  float inv_chi, float fl) {
  for (int64_t k = 0; k < len; ++k) {
    const float speed = std::sqrt((g0[k] * g0[k] + g1[k] * g1[k]) + g2[k] * g2[k]);
    const float f = speed > fmax ? fmax / std::max(speed, 1e-30f) : 1.0f;
    g0[k] *= f;
    g1[k] *= f;
    g2[k] *= f;
    gs[k] = std::sqrt((g0[k] * g0[k] + g1[k] * g1[k]) + g2[k] * g2[k]) * s[k];
    const float pl = l[k], ph = h[k];
    const float wchi = w[k] * std::min(std::max(pl * inv_chi, 0.0f), 1.0f);
    const float il = inverse_phi(pl, fl), ih = inverse_phi(ph, fl);
    const float du0 = l[lstride + k] * il - h[hstride + k] * ih;
    const float du1 = l[2 * lstride + k] * il - h[2 * hstride + k] * ih;
    const float du2 = l[3 * lstride + k] * il - h[3 * hstride + k] * ih;
    d[k] = fb * (wchi * du0 + s[k] * g0[k]);
    d[hstride + k] = fb * (wchi * du1 + s[k] * g1[k]);
    d[2 * hstride + k] = fb * (wchi * du2 + s[k] * g2[k]);
    d[3 * hstride + k] = s[k];
  }
}

// The velocity change of one update (guide_solve.guide_correction) over the cells of hr's
// block: dv = beta [W chi (u_LR - u_HR) + S g], g = grad psi with |g| clamped to max_speed
// (no position term when psi is empty), and S; with the largest |g| S over the block. psi
// lives on the solve's grid (``factor`` times the cell; guide_sources): interpolated
// trilinearly to the fine cells (F.interpolate's rule) over the block and a cell around it,
// then differentiated by torch.gradient's rule (central inside the grid, one-sided at its
// faces, 0 along an axis of one cell). lr, hr: (4, ...) blocks from ``lr_start``,
// ``hr_start`` (zero elsewhere); w, s: (nx, ny, nz); float32. Returns hr's block
// (4, n0, n1, n2): dv, then S. Row by row over plain arrays (the loops the compiler
// vectorises): psi interpolated along z once per coarse row, then across; the gradient; the
// change.
std::tuple<Tensor, double> guide_velocity(Tensor lr, std::vector<int64_t> lr_start, Tensor hr,
                                          std::vector<int64_t> hr_start, Tensor w, Tensor s,
                                          Tensor psi, int64_t factor, double cell, double beta,
                                          double max_speed, double phi_floor,
                                          double chi_full) {
  TORCH_CHECK(lr.dim() == 4 && lr.size(0) == 4 && hr.dim() == 4 && hr.size(0) == 4,
              "lr, hr: (4, n0, n1, n2)");
  TORCH_CHECK(w.dim() == 3 && s.sizes() == w.sizes(), "w, s: (nx, ny, nz)");
  TORCH_CHECK(factor >= 1, "factor: at least 1");
  const int64_t n[3] = {w.size(0), w.size(1), w.size(2)};
  int64_t m[3];
  for (int a = 0; a < 3; ++a) m[a] = (n[a] + factor - 1) / factor;
  const bool position = psi.numel() > 0;
  TORCH_CHECK(!position || (psi.dim() == 3 && psi.size(0) == m[0] && psi.size(1) == m[1] &&
                            psi.size(2) == m[2]), "psi: the solve's grid, or empty");
  lr = lr.contiguous();
  hr = hr.contiguous();
  w = w.contiguous();
  s = s.contiguous();
  if (position) psi = psi.contiguous();
  const Box hb = block_box(hr, hr_start, n), lb = block_box(lr, lr_start, n);
  const int64_t b[3] = {hr.size(1), hr.size(2), hr.size(3)}, hcells = b[0] * b[1] * b[2];
  Tensor dv = torch::empty_like(hr);
  float* D = dv.data_ptr<float>();
  const BlockView LV(lr, lb);
  const float* H = hr.data_ptr<float>();
  const float *W = w.data_ptr<float>(), *S = s.data_ptr<float>();
  const float fl = static_cast<float>(phi_floor);
  const float inv_chi = static_cast<float>(1.0 / chi_full);
  const float fb = static_cast<float>(beta), fmax = static_cast<float>(max_speed);
  const float fcell = static_cast<float>(cell);
  // psi on the fine cells of the block and one cell around it (within the grid)
  Box e{};
  for (int a = 0; a < 3; ++a) {
    e.lo[a] = std::max<int64_t>(hb.lo[a] - 1, 0);
    e.hi[a] = std::min<int64_t>(hb.hi[a] + 1, n[a]);
  }
  const int64_t es[3] = {e.size(0), e.size(1), e.size(2)};
  std::vector<float> fine(position ? es[0] * es[1] * es[2] : 0);
  if (position && hcells > 0) {
    const float* P = psi.data_ptr<float>();
    const Taps1 tx(e.lo[0], e.hi[0], factor, m[0]), ty(e.lo[1], e.hi[1], factor, m[1]),
        tz(e.lo[2], e.hi[2], factor, m[2]);
    // the coarse rows the block's cells read (the taps' indices rise with the cell), each
    // interpolated along z to the fine z cells once: wz0 psi[z0] + wz1 psi[z1]
    const int64_t x0 = tx.i0.front(), y0 = ty.i0.front();
    const int64_t rx = tx.i1.back() - x0 + 1, ry = ty.i1.back() - y0 + 1;
    std::vector<float> zrows(rx * ry * es[2]);
    at::parallel_for(0, rx * ry, grain(4 * es[2]), [&](int64_t rb, int64_t re) {
      for (int64_t row = rb; row < re; ++row) {
        const float* src = P + ((x0 + row / ry) * m[1] + y0 + row % ry) * m[2];
        float* out = zrows.data() + row * es[2];
        for (int64_t k = 0; k < es[2]; ++k)
          out[k] = (1.0f - tz.w1[k]) * src[tz.i0[k]] + tz.w1[k] * src[tz.i1[k]];
      }
    });
    auto zrow = [&](int64_t x, int64_t y) {
      return zrows.data() + ((x - x0) * ry + y - y0) * es[2];
    };
    at::parallel_for(0, es[0], grain(12 * es[1] * es[2]), [&](int64_t pb, int64_t pe) {
      for (int64_t i = pb; i < pe; ++i)
        for (int64_t j = 0; j < es[1]; ++j) {
          const int64_t xs[2] = {tx.i0[i], tx.i1[i]}, ys[2] = {ty.i0[j], ty.i1[j]};
          const float wx[2] = {1.0f - tx.w1[i], tx.w1[i]}, wy[2] = {1.0f - ty.w1[j], ty.w1[j]};
          const float* __restrict r00 = zrow(xs[0], ys[0]);
          const float* __restrict r01 = zrow(xs[0], ys[1]);
          const float* __restrict r10 = zrow(xs[1], ys[0]);
          const float* __restrict r11 = zrow(xs[1], ys[1]);
          float* __restrict out = fine.data() + (i * es[1] + j) * es[2];
          for (int64_t k = 0; k < es[2]; ++k) {
            float acc = 0.0f;
            acc += wx[0] * (wy[0] * r00[k]);
            acc += wx[0] * (wy[1] * r01[k]);
            acc += wx[1] * (wy[0] * r10[k]);
            acc += wx[1] * (wy[1] * r11[k]);
            out[k] = acc;
          }
        }
    });
  }
  const float two_cells = 2.0f * fcell;
  const int64_t step[2] = {es[1] * es[2], es[2]};
  std::vector<float> plane_largest(b[0], 0.0f);   // a max per x plane, then over the planes
  at::parallel_for(0, b[0], grain(60 * b[1] * b[2]), [&](int64_t pb, int64_t pe) {
  std::vector<float> g(3 * b[2]), gs(b[2]), lrow(4 * n[2]);
  for (int64_t bi = pb; bi < pe; ++bi) {
    float& largest = plane_largest[bi];
    const int64_t i = hb.lo[0] + bi;
    for (int64_t bj = 0; bj < b[1]; ++bj) {
      const int64_t j = hb.lo[1] + bj, k0 = hb.lo[2];
      const int64_t c = (i * n[1] + j) * n[2] + k0, q = (bi * b[1] + bj) * b[2];
      float *g0 = g.data(), *g1 = g0 + b[2], *g2 = g1 + b[2];
      std::fill(g.begin(), g.end(), 0.0f);
      if (position) {
        // the row of fine psi values at (i, j) from cell k0, and its neighbours' rows
        const int64_t qe = ((i - e.lo[0]) * es[1] + (j - e.lo[1])) * es[2] + (k0 - e.lo[2]);
        const float* row = fine.data() + qe;
        const int64_t at_ij[2] = {i, j};
        float* gx[2] = {g0, g1};
        for (int a = 0; a < 2; ++a) {
          if (n[a] < 2) continue;
          const int64_t d = step[a];
          if (at_ij[a] == 0) gradient_across(row, row + d, gx[a], b[2], fcell);
          else if (at_ij[a] == n[a] - 1) gradient_across(row - d, row, gx[a], b[2], fcell);
          else gradient_across(row - d, row + d, gx[a], b[2], two_cells);
        }
        for (int64_t bk = 0; bk < b[2]; ++bk)
          g2[bk] = gradient_at(row, bk, k0 + bk, n[2], 1, fcell);
      }
      load_row(LV, i, j, n[2], lrow.data());
      velocity_row(g0, g1, g2, lrow.data() + k0, n[2], H + q, hcells, W + c, S + c, D + q,
                   gs.data(), b[2], fb, fmax, inv_chi, fl);
      if (position)
        for (int64_t bk = 0; bk < b[2]; ++bk) largest = std::max(largest, gs[bk]);
    }
  }
  });
  float largest = 0.0f;
  for (const float v : plane_largest) largest = std::max(largest, v);
  return {dv, static_cast<double>(largest)};
}

// The guide's fields (4, nx, ny, nz) between two frames (guide_track.GuideTrack.at): phi by
// cubic Hermite interpolation, max(h00 phi0 + h01 phi1 + h (h10 r0 + h11 r1), 0) with r the
// frames' d phi / dt, and M = alpha M0 + s M1; c = (h00, h10, h01, h11, h, alpha, s). The
// torch body's float32 operations in its order (bit for bit).
Tensor hermite(Tensor f0, Tensor r0, Tensor f1, Tensor r1, std::vector<double> c) {
  TORCH_CHECK(f0.dim() == 4 && f0.size(0) == 4 && f1.sizes() == f0.sizes(),
              "f0, f1: (4, nx, ny, nz)");
  TORCH_CHECK(r0.sizes() == f0.sizes().slice(1) && r1.sizes() == r0.sizes(),
              "r0, r1: (nx, ny, nz)");
  TORCH_CHECK(f0.scalar_type() == torch::kFloat && f1.scalar_type() == torch::kFloat &&
              r0.scalar_type() == torch::kFloat && r1.scalar_type() == torch::kFloat,
              "float32 fields");
  TORCH_CHECK(c.size() == 7, "c: seven coefficients");
  f0 = f0.contiguous();
  f1 = f1.contiguous();
  r0 = r0.contiguous();
  r1 = r1.contiguous();
  const int64_t n = r0.numel();
  Tensor out = torch::empty_like(f0);
  float* o = out.data_ptr<float>();
  const float *A = f0.data_ptr<float>(), *B = f1.data_ptr<float>();
  const float *R0 = r0.data_ptr<float>(), *R1 = r1.data_ptr<float>();
  float k[7];
  for (int i = 0; i < 7; ++i) k[i] = static_cast<float>(c[i]);
  at::parallel_for(0, n, grain(8), [&](int64_t b, int64_t e) {
    for (int64_t q = b; q < e; ++q) {
      const float phi = (k[0] * A[q] + k[2] * B[q]) + k[4] * (k[1] * R0[q] + k[3] * R1[q]);
      o[q] = phi < 0.0f ? 0.0f : phi;
      for (int ch = 1; ch < 4; ++ch) o[ch * n + q] = k[5] * A[ch * n + q] + k[6] * B[ch * n + q];
    }
  });
  return out;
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

// The /guide record's encoding of float32 values f: float16 (round to nearest even, as
// numpy's astype), little-endian, base64 with padding (guide_grid.encode, bit for bit).
std::string encode_half(Tensor f) {
  TORCH_CHECK(f.scalar_type() == torch::kFloat && f.device().is_cpu(), "float32 on the CPU");
  f = f.contiguous();
  const int64_t count = f.numel();
  const float* x = f.data_ptr<float>();
  const int64_t bytes = 2 * count, quads = (bytes + 2) / 3;
  std::string out(4 * quads, '=');
  static const char* alphabet =
      "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  auto byte = [&](int64_t b) -> uint32_t {   // byte b of the little-endian float16 stream
    const uint16_t h = c10::Half(x[b / 2]).x;
    return b % 2 ? (h >> 8) & 0xff : h & 0xff;
  };
  at::parallel_for(0, quads, 4096, [&](int64_t b, int64_t e) {
    for (int64_t q = b; q < e; ++q) {
      const int64_t at = 3 * q, left = std::min<int64_t>(3, bytes - at);
      const uint32_t word = (byte(at) << 16) | (left > 1 ? byte(at + 1) << 8 : 0) |
                            (left > 2 ? byte(at + 2) : 0);
      out[4 * q] = alphabet[(word >> 18) & 63];
      out[4 * q + 1] = alphabet[(word >> 12) & 63];
      if (left > 1) out[4 * q + 2] = alphabet[(word >> 6) & 63];
      if (left > 2) out[4 * q + 3] = alphabet[word & 63];
    }
  });
  return out;
}

// ``count`` float32 values from the /guide record's encoding: float16 little-endian, base64
// (guide_grid.decode; Python's base64 decoder takes 12 ms for a 260 000-cell frame's momentum
// on a 2-core VM, this pass about 1 ms). A malformed text is a ValueError naming what is wrong.
void decode_half_into(const std::string& text, int64_t count, float* o);

Tensor decode_half(const std::string& text, int64_t count) {
  Tensor out = torch::empty({count}, torch::kFloat);
  decode_half_into(text, count, out.data_ptr<float>());
  return out;
}

// One guide frame over the whole grid from its decoded values over ``box`` (i0, j0, k0, i1,
// j1, k1): values phi, then the three components of M, each (i1 - i0, j1 - j0, k1 - k0) in C
// order. Returns (fields (4, nx, ny, nz), zero outside the box, and d phi / dt = -div M by
// torch.gradient's differences: central inside, one-sided at the faces, 0 along an axis of
// one cell; the axes summed x, y, z as GuideTrack.divergence, over the box and a cell around
// it, zero beyond).
std::tuple<Tensor, Tensor> frame_from_values(Tensor values, std::vector<int64_t> shape,
                                             double cell, std::vector<int64_t> box) {
  TORCH_CHECK(values.scalar_type() == torch::kFloat && values.device().is_cpu(),
              "values: float32 on the CPU");
  TORCH_CHECK(shape.size() == 3 && box.size() == 6, "shape: three values, box: six");
  for (int a = 0; a < 3; ++a)
    if (!(0 <= box[a] && box[a] <= box[3 + a] && box[3 + a] <= shape[a]))
      throw pybind11::value_error("box: outside the grid");
  const int64_t nx = shape[0], ny = shape[1], nz = shape[2], n = nx * ny * nz;
  const int64_t i0 = box[0], j0 = box[1], k0 = box[2];
  const int64_t bx = box[3] - i0, by = box[4] - j0, bz = box[5] - k0;
  if (values.numel() != 4 * bx * by * bz)
    throw pybind11::value_error("a frame holds " + std::to_string(values.numel()) +
                                " values, its box " + std::to_string(4 * bx * by * bz));
  values = values.contiguous();
  const float* block = values.data_ptr<float>();
  Tensor f = torch::zeros({4, nx, ny, nz}, torch::kFloat);
  float* F = f.data_ptr<float>();
  for (int64_t c = 0; c < 4; ++c)
    for (int64_t i = 0; i < bx; ++i)
      for (int64_t j = 0; j < by; ++j)
        std::copy_n(block + ((c * bx + i) * by + j) * bz, bz,
                    F + c * n + ((i0 + i) * ny + (j0 + j)) * nz + k0);
  int64_t lo[3], hi[3];
  for (int a = 0; a < 3; ++a) {
    lo[a] = std::max<int64_t>(box[a] - 1, 0);
    hi[a] = std::min<int64_t>(box[3 + a] + 1, shape[a]);
  }
  Tensor rate = torch::zeros({nx, ny, nz}, torch::kFloat);
  float* R = rate.data_ptr<float>();
  const float h = static_cast<float>(cell);
  at::parallel_for(lo[0], std::max(lo[0], hi[0]), grain(12 * ny * nz), [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i)
      for (int64_t j = lo[1]; j < hi[1]; ++j)
        for (int64_t k = lo[2]; k < hi[2]; ++k) {
          const int64_t c = (i * ny + j) * nz + k;
          const float div = (gradient_at(F + n, c, i, nx, ny * nz, h)
                             + gradient_at(F + 2 * n, c, j, ny, nz, h))
                            + gradient_at(F + 3 * n, c, k, nz, 1, h);
          R[c] = -div;
        }
  });
  return {f, rate};
}

// float16 bits of n float32 values, rounded to nearest even as c10::Half rounds them. On an
// x86 CPU with F16C (every one since 2012) by its conversion instruction, four at a time,
// about ten times faster than c10::Half's arithmetic; a NaN then takes c10::Half's bits (the
// instruction keeps the payload's top bits, c10::Half writes a canonical quiet NaN). Elsewhere
// c10::Half.
#if defined(__x86_64__) && defined(__GNUC__)
__attribute__((target("f16c"))) void to_half_f16c(const float* x, uint16_t* h, int64_t n) {
  int64_t i = 0;
  for (; i + 4 <= n; i += 4) {
    const __m128i v = _mm_cvtps_ph(_mm_loadu_ps(x + i), _MM_FROUND_TO_NEAREST_INT);
    _mm_storel_epi64(reinterpret_cast<__m128i*>(h + i), v);
  }
  for (; i < n; ++i) h[i] = c10::Half(x[i]).x;
}
#endif

void to_half(const float* x, uint16_t* h, int64_t n) {
#if defined(__x86_64__) && defined(__GNUC__)
  static const bool f16c = __builtin_cpu_supports("f16c");
  if (f16c) {
    to_half_f16c(x, h, n);
    for (int64_t i = 0; i < n; ++i)
      if (std::isnan(x[i])) h[i] = c10::Half(x[i]).x;
    return;
  }
#endif
  for (int64_t i = 0; i < n; ++i) h[i] = c10::Half(x[i]).x;
}

// float16 little-endian values of f (float32, C order), byte-shuffled: every value's low
// byte, then every value's high byte (the sign, exponent and top mantissa bits vary slowly
// over a smooth field: zstd compresses them well). The /guide record's attached encoding.
pybind11::bytes pack_half(Tensor f) {
  TORCH_CHECK(f.scalar_type() == torch::kFloat && f.device().is_cpu(), "float32 on the CPU");
  f = f.contiguous();
  const int64_t n = f.numel();
  const float* x = f.data_ptr<float>();
  std::string out(2 * n, '\0');
  at::parallel_for(0, n, 8192, [&](int64_t b, int64_t e) {
    std::vector<uint16_t> h(e - b);
    to_half(x + b, h.data(), e - b);
    for (int64_t i = b; i < e; ++i) {
      out[i] = static_cast<char>(h[i - b] & 0xff);
      out[n + i] = static_cast<char>(h[i - b] >> 8);
    }
  });
  return pybind11::bytes(out);
}

// The /guide record of fields f (C, n0, n1, n2) float32: (lo, hi, bytes), the smallest box of
// cells holding every cell where some field is not +0 once rounded to float16 (its bits, so
// that a -0 is kept: guide_track.active_box) and the fields over that box as pack_half packs
// them; ([0, 0, 0], [0, 0, 0], no bytes) when there is no such cell. One conversion to float16
// (to_half) for both, instead of torch's for the box and pack_half's for the values.
std::tuple<std::vector<int64_t>, std::vector<int64_t>, pybind11::bytes> pack_active(Tensor f) {
  TORCH_CHECK(f.dim() == 4 && f.scalar_type() == torch::kFloat && f.device().is_cpu(),
              "f: (C, n0, n1, n2) float32 on the CPU");
  f = f.contiguous();
  const int64_t C = f.size(0), n0 = f.size(1), n1 = f.size(2), n2 = f.size(3);
  const int64_t n = n0 * n1 * n2;
  const float* x = f.data_ptr<float>();
  std::vector<uint16_t> bits(C * n);
  at::parallel_for(0, C * n, 16384, [&](int64_t b, int64_t e) {
    to_half(x + b, bits.data() + b, e - b);
  });
  // per x plane the j and k range of its held cells: (j_lo, j_hi, k_lo, k_hi), j_hi < 0: none
  std::vector<std::array<int64_t, 4>> plane(n0);
  at::parallel_for(0, n0, grain(4 * C * n1 * n2), [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {
      std::array<int64_t, 4> r = {n1, -1, n2, -1};
      for (int64_t j = 0; j < n1; ++j)
        for (int64_t k = 0; k < n2; ++k) {
          const int64_t c = (i * n1 + j) * n2 + k;
          bool held = false;
          for (int64_t ch = 0; ch < C; ++ch) held = held || bits[ch * n + c] != 0;
          if (held) {
            r[0] = std::min(r[0], j);
            r[1] = std::max(r[1], j);
            r[2] = std::min(r[2], k);
            r[3] = std::max(r[3], k);
          }
        }
      plane[i] = r;
    }
  });
  std::vector<int64_t> lo = {n0, n1, n2}, hi = {-1, -1, -1};
  for (int64_t i = 0; i < n0; ++i) {
    if (plane[i][1] < 0) continue;
    lo[0] = std::min(lo[0], i);
    hi[0] = std::max(hi[0], i);
    lo[1] = std::min(lo[1], plane[i][0]);
    hi[1] = std::max(hi[1], plane[i][1]);
    lo[2] = std::min(lo[2], plane[i][2]);
    hi[2] = std::max(hi[2], plane[i][3]);
  }
  if (hi[0] < 0) return {{0, 0, 0}, {0, 0, 0}, pybind11::bytes()};
  for (int a = 0; a < 3; ++a) ++hi[a];
  const int64_t s[3] = {hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]};
  const int64_t count = C * s[0] * s[1] * s[2], row = s[2];
  std::string out(2 * count, '\0');
  // the box's rows (ch, i, j), each s[2] values, in C order
  at::parallel_for(0, C * s[0] * s[1], grain(2 * row), [&](int64_t b, int64_t e) {
    for (int64_t q = b; q < e; ++q) {
      const int64_t ch = q / (s[0] * s[1]), i = lo[0] + (q / s[1]) % s[0], j = lo[1] + q % s[1];
      const uint16_t* src = bits.data() + ch * n + (i * n1 + j) * n2 + lo[2];
      char* low = &out[q * row];
      char* high = &out[count + q * row];
      for (int64_t k = 0; k < row; ++k) {
        low[k] = static_cast<char>(src[k] & 0xff);
        high[k] = static_cast<char>(src[k] >> 8);
      }
    }
  });
  return {lo, hi, pybind11::bytes(out)};
}

// ``count`` float32 values from their byte-shuffled float16 bytes (the inverse of pack_half)
void unpack_half_into(const pybind11::bytes& raw, int64_t count, float* block) {
  char* data = nullptr;
  Py_ssize_t size = 0;
  if (PyBytes_AsStringAndSize(raw.ptr(), &data, &size) != 0) throw pybind11::error_already_set();
  if (size != 2 * count)
    throw pybind11::value_error("a frame holds " + std::to_string(size / 2) +
                                " values, its box " + std::to_string(count));
  const unsigned char* u = reinterpret_cast<const unsigned char*>(data);
  at::parallel_for(0, count, 8192, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i)
      block[i] = static_cast<float>(
          at::Half(static_cast<uint16_t>(u[i] | (u[count + i] << 8)), at::Half::from_bits()));
  });
}

Tensor unpack_half(pybind11::bytes raw, int64_t count) {
  Tensor out = torch::empty({count}, torch::kFloat);
  unpack_half_into(raw, count, out.data_ptr<float>());
  return out;
}


void decode_half_into(const std::string& text, int64_t count, float* o) {
  static const auto table = [] {
    std::array<int8_t, 256> t{};
    t.fill(-1);
    const char* alphabet = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    for (int i = 0; i < 64; ++i) t[static_cast<unsigned char>(alphabet[i])] = i;
    return t;
  }();
  const size_t len = text.size();
  if (len % 4 != 0) throw pybind11::value_error("base64: the text's length is not a multiple of 4");
  size_t pad = 0;
  if (len >= 1 && text[len - 1] == '=') ++pad;
  if (len >= 2 && text[len - 2] == '=') ++pad;
  const size_t bytes = len / 4 * 3 - pad;
  if (bytes != static_cast<size_t>(2 * count))
    throw pybind11::value_error("a field holds " + std::to_string(bytes / 2) +
                                " values, the grid " + std::to_string(count));
  std::vector<uint8_t> raw(len / 4 * 3);
  const unsigned char* t = reinterpret_cast<const unsigned char*>(text.data());
  std::atomic<bool> bad{false};
  at::parallel_for(0, static_cast<int64_t>(len / 4), 4096, [&](int64_t b, int64_t e) {
    for (int64_t q = b; q < e; ++q) {
      int v[4];
      for (int k = 0; k < 4; ++k) {
        const size_t at = 4 * q + k;
        const bool padding = t[at] == '=' && at >= len - pad;
        v[k] = padding ? 0 : table[t[at]];
      }
      if ((v[0] | v[1] | v[2] | v[3]) < 0) bad = true;
      const uint32_t word = (v[0] << 18) | (v[1] << 12) | (v[2] << 6) | v[3];
      raw[3 * q] = static_cast<uint8_t>(word >> 16);
      raw[3 * q + 1] = static_cast<uint8_t>(word >> 8);
      raw[3 * q + 2] = static_cast<uint8_t>(word);
    }
  });
  if (bad) throw pybind11::value_error("base64: a character outside the alphabet");
  at::parallel_for(0, count, 8192, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {   // little-endian float16, widened exactly
      const at::Half h(static_cast<uint16_t>(raw[2 * i] | (raw[2 * i + 1] << 8)),
                       at::Half::from_bits());
      o[i] = static_cast<float>(h);
    }
  });
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("screened_poisson", &screened_poisson);
  m.def("deposit", &deposit);
  m.def("smooth", &smooth);
  m.def("sample", &sample);
  m.def("guide_sources", &guide_sources);
  m.def("guide_velocity", &guide_velocity);
  m.def("decode_half", &decode_half);
  m.def("frame_from_values", &frame_from_values);
  m.def("pack_half", &pack_half);
  m.def("pack_active", &pack_active);
  m.def("unpack_half", &unpack_half);
  m.def("encode_half", &encode_half);
  m.def("region_weights", &region_weights);
  m.def("hermite", &hermite);
}
