// The position term's screened Poisson solve (guide_solve.screened_poisson): Jacobi-
// preconditioned conjugate gradients, the whole loop in one call, three fused passes an
// iteration, the sums per fixed block added in block order.
#pragma once

#include "guide_common.h"

namespace {

// out[c] = (A p)_c over cells [b, e) (Operator, below: kappa, the upper faces' coefficients
// along x, y, z and p's strides; p and the coefficients have a stride's zeros below cell 0)
GUIDE_CLONES
void stencil_apply(const float* __restrict kp, const float* __restrict X,
                   const float* __restrict Y, const float* __restrict Z,
                   const float* __restrict p, float* __restrict out, int64_t Sx, int64_t Sy,
                   int64_t b, int64_t e) {
  for (int64_t c = b; c < e; ++c) {
    const float pc = p[c];
    out[c] = kp[c] * pc + ((X[c] * (pc - p[c + Sx]) + X[c - Sx] * (pc - p[c - Sx]))
                           + (Y[c] * (pc - p[c + Sy]) + Y[c - Sy] * (pc - p[c - Sy]))
                           + (Z[c] * (pc - p[c + 1]) + Z[c - 1] * (pc - p[c - 1])));
  }
}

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
    stencil_apply(kappa.data(), wx.data() + sx, wy.data() + sx, wz.data() + sx, p, out, sx,
                  sy, b, e);
  }
};

// sum of u w (float32 products) in float64 over [b, e), four partial sums in a fixed order
// (each its own values in order, in either clone)
GUIDE_CLONES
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

// x += alpha p, r -= alpha A p, z = r / diag over cells [b, e)
GUIDE_CLONES
void cg_step(float* __restrict x, float* __restrict r, float* __restrict z,
             const float* __restrict p, const float* __restrict ap,
             const float* __restrict diag, float alpha, int64_t b, int64_t e) {
  for (int64_t c = b; c < e; ++c) {
    x[c] += alpha * p[c];
    r[c] -= alpha * ap[c];
  }
  for (int64_t c = b; c < e; ++c) z[c] = r[c] / diag[c];
}

// p = z + beta p over cells [b, e)
GUIDE_CLONES
void cg_direction(float* __restrict p, const float* __restrict z, float beta, int64_t b,
                  int64_t e) {
  for (int64_t c = b; c < e; ++c) p[c] = z[c] + beta * p[c];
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
      cg_step(x, r, z, p, ap, diag, alpha, b, e);
      return std::array<double, 2>{dot(r, r, b, e), dot(r, z, b, e)};
    });
    ++it;
    res = std::sqrt(sums[0]) / bnorm;
    if (res <= tolerance) break;
    const float beta = static_cast<float>(sums[1] / rz);
    blocked<0>(n, [=](int64_t b, int64_t e) {
      cg_direction(p, z, beta, b, e);
      return std::array<double, 0>{};
    });
    rz = sums[1];
  }
  return {psi, it, res};
}

}  // namespace
