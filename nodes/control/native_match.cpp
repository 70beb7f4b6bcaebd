// Native CPU kernels of standard and blended matching (nodes/control/sampling.py,
// nodes/control/correction.py): the match-point samples, the sums of the correction's
// preconditioner blocks, and the spread of the conjugate-gradient multipliers to the
// particles, each as one pass over the (match point, particle) pairs.
//
// The pairs come sorted by match point (the radius search's order, kept by the filter that
// drops pairs beyond a point's own radius): ``offsets`` (K + 1) bounds each point's run. The
// torch bodies are a few dozen small tensor operations on a few thousand pairs, so their cost
// is dispatch, not arithmetic; here each is one loop. The arithmetic is the torch body's, in
// float64, in the same order: every per-pair product as torch forms it (g * v, g * cross(v,
// r) with sampling.cross's products and differences, (g^2 r_a) r_b), and every sum accumulated
// from zero in pair order, which is what index_add_ does on the CPU; so the results are bit for
// bit the torch path's (tests/test_native_match.py). One thread: the sums are tiny and their
// order is fixed.
#include <torch/extension.h>

#include <cmath>
#include <algorithm>
#include <cstdint>
#include <limits>
#include <tuple>
#include <vector>

namespace {

using torch::Tensor;

void check_pairs(const Tensor& offsets, const Tensor& k, const Tensor& p, const Tensor& r,
                 const Tensor& g) {
  TORCH_CHECK(offsets.dtype() == torch::kInt64 && offsets.dim() == 1 && offsets.numel() >= 1,
              "offsets: int64 (K + 1)");
  TORCH_CHECK(p.dtype() == torch::kInt64 && p.dim() == 1, "p: int64 (P)");
  TORCH_CHECK(r.dtype() == torch::kFloat64 && r.dim() == 2 && r.size(1) == 3 &&
                  r.size(0) == p.size(0),
              "r: float64 (P, 3)");
  TORCH_CHECK(g.dtype() == torch::kFloat64 && g.dim() == 1 && g.size(0) == p.size(0),
              "g: float64 (P)");
  TORCH_CHECK(k.dtype() == torch::kInt64 && k.dim() == 1 && k.size(0) == p.size(0),
              "k: int64 (P)");
  for (const Tensor* t : {&offsets, &k, &p, &r, &g})
    TORCH_CHECK(t->device().is_cpu() && t->is_contiguous(), "CPU contiguous tensors");
  const int64_t* o = offsets.data_ptr<int64_t>();
  const int64_t* kq = k.data_ptr<int64_t>();
  const int64_t kk = offsets.numel() - 1;
  TORCH_CHECK(o[0] == 0 && o[kk] == p.size(0), "offsets must run from 0 to the pair count");
  for (int64_t c = 0; c < kk; ++c) {
    TORCH_CHECK(o[c] <= o[c + 1], "offsets must not decrease");
    for (int64_t q = o[c]; q < o[c + 1]; ++q)     // the pairs sorted by point, as they bound
      TORCH_CHECK(kq[q] == c, "pair ", q, " belongs to point ", kq[q], ", not ", c,
                  ": the pairs must be sorted by match point");
  }
}

void check_index(const Tensor& p, int64_t n) {
  const int64_t* pp = p.data_ptr<int64_t>();
  for (int64_t q = 0; q < p.numel(); ++q)
    TORCH_CHECK(pp[q] >= 0 && pp[q] < n, "particle index ", pp[q], " out of range [0, ", n, ")");
}

// sampling.cross(a, b): two products and a difference per component (-ffp-contract=off: no
// fused multiply-add)
inline void cross(const double* a, const double* b, double* out) {
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

// One pair's terms of the samples' moments: m1 += w v, m2 += w cross(v, r) (sampling.moments)
inline void add_moments(double w, const double* v, const double* r, double* m1, double* m2) {
  double c[3];
  cross(v, r, c);
  for (int a = 0; a < 3; ++a) {
    m1[a] += w * v[a];
    m2[a] += w * c[a];
  }
}

// dv (N, 3, zeroed) += sum_k g_kp (lambda_k + cross(r_kp, mu_k)) in pair order, y (K, 6) the
// rows (lambda, mu) (correction.spread)
void spread_into(int64_t kk, const int64_t* o, const int64_t* pp, const double* rr,
                 const double* gg, const double* y, double* dv) {
  for (int64_t k = 0; k < kk; ++k) {
    const double* lam = y + 6 * k;
    const double* mu = lam + 3;
    for (int64_t q = o[k]; q < o[k + 1]; ++q) {
      double c[3];
      cross(rr + 3 * q, mu, c);
      double* dp = dv + 3 * pp[q];
      for (int a = 0; a < 3; ++a) dp[a] += gg[q] * (lam[a] + c[a]);
    }
  }
}

// per point: sum_g, max_g (at least 0), sum g v (3), sum g cross(v, r) (3), sum g r (3):
// (K, 11), v gathered as float64 (sampling.sample and sampling.moments)
template <typename scalar_t>
Tensor sample_sums_impl(const Tensor& offsets, const Tensor& p, const Tensor& r, const Tensor& g,
                        const Tensor& v) {
  const int64_t kk = offsets.numel() - 1;
  auto out = torch::zeros({kk, 11}, r.options());
  const int64_t* o = offsets.data_ptr<int64_t>();
  const int64_t* pp = p.data_ptr<int64_t>();
  const double* rr = r.data_ptr<double>();
  const double* gg = g.data_ptr<double>();
  const scalar_t* vv = v.data_ptr<scalar_t>();
  double* res = out.data_ptr<double>();
  for (int64_t k = 0; k < kk; ++k) {
    double* s = res + 11 * k;
    for (int64_t q = o[k]; q < o[k + 1]; ++q) {
      const double w = gg[q];
      const double* rq = rr + 3 * q;
      const double gv[3] = {static_cast<double>(vv[3 * pp[q]]),
                            static_cast<double>(vv[3 * pp[q] + 1]),
                            static_cast<double>(vv[3 * pp[q] + 2])};
      s[0] += w;
      s[1] = (w > s[1] || std::isnan(w)) ? w : s[1];   // NaN kept, as amax keeps it
      add_moments(w, gv, rq, s + 2, s + 5);
      for (int a = 0; a < 3; ++a) s[8 + a] += w * rq[a];
    }
  }
  return out;
}

Tensor sample_sums(Tensor offsets, Tensor k, Tensor p, Tensor r, Tensor g, Tensor v) {
  check_pairs(offsets, k, p, r, g);
  TORCH_CHECK(v.device().is_cpu() && v.is_contiguous() && v.dim() == 2 && v.size(1) == 3,
              "v: CPU contiguous (N, 3)");
  check_index(p, v.size(0));
  if (v.scalar_type() == torch::kFloat32) return sample_sums_impl<float>(offsets, p, r, g, v);
  TORCH_CHECK(v.scalar_type() == torch::kFloat64, "v: float32 or float64");
  return sample_sums_impl<double>(offsets, p, r, g, v);
}

// per point: sum g^2 (1), sum g^2 r (3), sum (g^2 r_a) r_b (9, row-major): (K, 13)
// (correction.block_inverses)
Tensor block_sums(Tensor offsets, Tensor k, Tensor p, Tensor r, Tensor g) {
  check_pairs(offsets, k, p, r, g);
  const int64_t kk = offsets.numel() - 1;
  auto out = torch::zeros({kk, 13}, r.options());
  const int64_t* o = offsets.data_ptr<int64_t>();
  const double* rr = r.data_ptr<double>();
  const double* gg = g.data_ptr<double>();
  double* res = out.data_ptr<double>();
  for (int64_t k = 0; k < kk; ++k) {
    double* s = res + 13 * k;
    for (int64_t q = o[k]; q < o[k + 1]; ++q) {
      const double g2 = gg[q] * gg[q];
      const double* rq = rr + 3 * q;
      s[0] += g2;
      for (int a = 0; a < 3; ++a) {
        s[1 + a] += g2 * rq[a];
        const double ga = g2 * rq[a];
        for (int b = 0; b < 3; ++b) s[4 + 3 * a + b] += ga * rq[b];
      }
    }
  }
  return out;
}

// dv (N, 3) of the multipliers y (K, 6): dv_p = sum_k g_kp (lambda_k + cross(r_kp, mu_k)),
// summed in pair order (correction.spread)
Tensor spread(Tensor offsets, Tensor k, Tensor p, Tensor r, Tensor g, Tensor y, int64_t n) {
  check_pairs(offsets, k, p, r, g);
  TORCH_CHECK(y.device().is_cpu() && y.dtype() == torch::kFloat64 && y.is_contiguous() &&
                  y.dim() == 2 &&
                  y.size(1) == 6 && y.size(0) == offsets.numel() - 1,
              "y: contiguous float64 (K, 6)");
  check_index(p, n);
  auto dv = torch::zeros({n, 3}, r.options());
  spread_into(offsets.numel() - 1, offsets.data_ptr<int64_t>(), p.data_ptr<int64_t>(),
              r.data_ptr<double>(), g.data_ptr<double>(), y.data_ptr<double>(),
              dv.data_ptr<double>());
  return dv;
}

// The minimum-norm correction's preconditioned conjugate gradients on the multipliers
// (correction.min_norm_correction, whose loop this is, step for step): A y = b with
// A y = act * constraints(spread(act * y)), the preconditioner act * (pinv @ res), stopping when
// both scaled residuals are under the tolerance, when rz falls under 1e-24 rz0, at a
// non-positive curvature or after max_iterations. Returns (y (K, 6), iterations, the two
// residuals). The dot products and norms are summed in a fixed order here (point by point),
// not torch's: the result is the torch loop's to float64 rounding
// (tests/test_native_match.py).
std::tuple<Tensor, int64_t, double, double> min_norm_cg(Tensor offsets, Tensor k, Tensor p,
                                                         Tensor r, Tensor g, Tensor pinv,
                                                         Tensor b, Tensor act, Tensor scale,
                                                         int64_t n, double tolerance,
                                                         int64_t max_iterations) {
  check_pairs(offsets, k, p, r, g);
  check_index(p, n);
  const int64_t kk = offsets.numel() - 1;
  for (const Tensor* t : {&pinv, &b, &act, &scale})
    TORCH_CHECK(t->device().is_cpu() && t->is_contiguous() && t->dtype() == torch::kFloat64,
                "pinv, b, act, scale: contiguous float64 CPU tensors");
  TORCH_CHECK(pinv.dim() == 3 && pinv.size(0) == kk && pinv.size(1) == 6 && pinv.size(2) == 6 &&
                  b.dim() == 2 && b.size(0) == kk && b.size(1) == 6 && act.numel() == kk &&
                  scale.dim() == 2 && scale.size(0) == kk && scale.size(1) == 6,
              "min_norm_cg: pinv (K, 6, 6), b and scale (K, 6), act (K)");
  const int64_t* o = offsets.data_ptr<int64_t>();
  const int64_t* pp = p.data_ptr<int64_t>();
  const double* rr = r.data_ptr<double>();
  const double* gg = g.data_ptr<double>();
  const double* P = pinv.data_ptr<double>();
  const double* A = act.data_ptr<double>();
  const double* S = scale.data_ptr<double>();
  const int64_t m = 6 * kk;
  std::vector<double> y(m, 0.0), res(b.data_ptr<double>(), b.data_ptr<double>() + m), z(m),
      d(m), ad(m), dv(3 * n);
  std::vector<double> ya(m);
  auto apply = [&](const std::vector<double>& x, std::vector<double>& out) {
    for (int64_t i = 0; i < m; ++i) ya[i] = A[i / 6] * x[i];
    std::fill(dv.begin(), dv.end(), 0.0);
    spread_into(kk, o, pp, rr, gg, ya.data(), dv.data());
    for (int64_t c = 0; c < kk; ++c) {
      double s1[3] = {0, 0, 0}, s2[3] = {0, 0, 0};
      for (int64_t q = o[c]; q < o[c + 1]; ++q)
        add_moments(gg[q], dv.data() + 3 * pp[q], rr + 3 * q, s1, s2);
      for (int a = 0; a < 3; ++a) {
        out[6 * c + a] = A[c] * s1[a];
        out[6 * c + 3 + a] = A[c] * s2[a];
      }
    }
  };
  auto precondition = [&](const std::vector<double>& x, std::vector<double>& out) {
    for (int64_t c = 0; c < kk; ++c)
      for (int i = 0; i < 6; ++i) {
        double acc = 0.0;
        for (int j = 0; j < 6; ++j) acc += P[(c * 6 + i) * 6 + j] * x[6 * c + j];
        out[6 * c + i] = A[c] * acc;
      }
  };
  auto dot = [&](const std::vector<double>& u, const std::vector<double>& v) {
    double acc = 0.0;
    for (int64_t i = 0; i < m; ++i) acc += u[i] * v[i];
    return acc;
  };
  auto residuals = [&](double& r1, double& r2) {
    r1 = r2 = 0.0;
    for (int64_t c = 0; c < kk; ++c) {
      double e[2];
      for (int h = 0; h < 2; ++h) {
        double s2 = 0.0;
        for (int a = 0; a < 3; ++a) {
          const double v = res[6 * c + 3 * h + a] / S[6 * c + 3 * h + a];   // S >= 1e-300
          s2 += v * v;
        }
        e[h] = std::sqrt(s2) * A[c];
      }
      r1 = (e[0] > r1 || std::isnan(e[0])) ? e[0] : r1;   // NaN kept, as torch's max
      r2 = (e[1] > r2 || std::isnan(e[1])) ? e[1] : r2;
    }
  };
  precondition(res, z);
  d = z;
  double rz = dot(res, z);
  const double rz0 = rz;
  double r1, r2;
  residuals(r1, r2);
  int64_t it = 0;
  while (it < max_iterations && std::max(r1, r2) > tolerance && rz > 1e-24 * rz0) {
    apply(d, ad);
    const double dad = dot(d, ad);
    if (!(dad > 0.0)) break;
    const double alpha = rz / dad;
    for (int64_t i = 0; i < m; ++i) {
      y[i] += alpha * d[i];
      res[i] -= alpha * ad[i];
    }
    ++it;
    residuals(r1, r2);
    precondition(res, z);
    const double rz_new = dot(res, z);
    const double beta = rz_new / rz;
    for (int64_t i = 0; i < m; ++i) d[i] = z[i] + beta * d[i];
    rz = rz_new;
  }
  Tensor out = torch::from_blob(y.data(), {kk, 6}, torch::kFloat64).clone();
  return {out, it, r1, r2};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("sample_sums", &sample_sums);
  m.def("block_sums", &block_sums);
  m.def("spread", &spread);
  m.def("min_norm_cg", &min_norm_cg);
}
