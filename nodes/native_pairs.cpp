// Fused CPU kernels of the SPH pair passes (nodes/native_pairs.py).
//
// Each kernel computes, for every receiving row k, the sum over its pairs p in
// [offsets[k], offsets[k+1]) (pairs sorted by row, CSR offsets) of the value that the matching
// torch body in nodes/density.py / nodes/forces.py computes for that pair, in one loop: no
// per-pair temporaries. The per-pair arithmetic is written operation by operation in the
// order of the torch body, and each row's pairs are summed in pair order from 0 (as
// torch.segment_reduce does); built with -ffp-contract=off (no fused multiply-adds), so the
// results match the torch path to the rounding of its own elementwise kernels. Rows are
// independent and go to torch's OpenMP threads (at::parallel_for): the results do not depend
// on the thread count.
//
// Scalar constants come as doubles (what Python computed) and are rounded once to the
// tensor's dtype, as torch does with a Python scalar. An empty `self_index` tensor means "the
// pair's receiving particle is the row" (the body's index tensor is the sorted index itself).
// At the end, DFSPH's Jacobi iteration fused (the residual; the kappa update with the pressure
// acceleration and Adami's wall pressure), one call each in place of some thirty tensor
// operations, and a whole solve of those iterations in one call (dfsph_solve).

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <limits>
#include <optional>
#include <tuple>
#include <utility>
#include <vector>

namespace {

using at::Tensor;

constexpr int64_t GRAIN = 64;   // rows per unit of parallel work

template <typename T> inline T clamp_min(T x, T lo) { return x < lo ? lo : x; }  // NaN stays

// Sum over each row's pairs of the W values `pair(k, p, v)` writes; out is (n, W).
template <typename T, int W, typename F>
Tensor row_sums(const Tensor& offsets, const Tensor& like, F pair) {
  TORCH_CHECK(offsets.dtype() == torch::kInt64 && offsets.dim() == 1 && offsets.numel() >= 1,
              "offsets: int64 (n + 1,)");
  const int64_t n = offsets.numel() - 1;
  Tensor out = W == 1 ? torch::empty({n}, like.options()) : torch::empty({n, W}, like.options());
  const int64_t* off = offsets.data_ptr<int64_t>();
  T* o = out.data_ptr<T>();
  at::parallel_for(0, n, GRAIN, [&](int64_t k0, int64_t k1) {
    for (int64_t k = k0; k < k1; ++k) {
      T acc[W];
      for (int c = 0; c < W; ++c) acc[c] = T(0);
      for (int64_t p = off[k]; p < off[k + 1]; ++p) {
        T v[W];
        pair(k, p, v);
        for (int c = 0; c < W; ++c) acc[c] = acc[c] + v[c];
      }
      for (int c = 0; c < W; ++c) o[k * W + c] = acc[c];
    }
  });
  return out;
}

// Accessors: contiguous copies (no-ops for the usual contiguous inputs). An empty array reads
// as zeros at index 0: its data pointer may be null.
template <typename T> const T* zeros3() { static const T z[3] = {}; return z; }
template <typename T> struct Axes {   // (3, P) or (3, N) rows
  Tensor t; const T* a0; const T* a1; const T* a2;
  explicit Axes(const Tensor& x) : t(x.contiguous()) {
    TORCH_CHECK(t.dim() == 2 && t.size(0) == 3, "expected (3, K) rows");
    const int64_t k = t.size(1);
    a0 = t.data_ptr<T>(); a1 = a0 + k; a2 = a1 + k;
    if (k == 0) a0 = a1 = a2 = zeros3<T>();
  }
};
template <typename T> struct Vec {
  Tensor t; const T* d;
  explicit Vec(const Tensor& x) : t(x.contiguous()), d(t.data_ptr<T>()) {
    if (t.numel() == 0) d = zeros3<T>();
  }
  T operator[](int64_t i) const { return d[i]; }
};
// The largest entry of an int64 index tensor (INT64_MAX when one is negative), remembered for
// the tensors seen last: a neighbour list's j and bj are read by a dozen passes a step, and
// scanning them in every pass cost a quarter of a pass. An entry is the tensor itself (a weak
// reference: while it is held the tensor's memory cannot be freed and another take its place
// unnoticed), its data pointer and length, and its version counter, which every write through
// the tensor or a view of it moves; inference tensors, which have no version counter, are
// scanned every time. The contract: an index is not written behind its own counter's back
// (through .numpy(), .data or a raw pointer) after a pass has read it; the neighbour search's
// are never written once built. Called with the GIL held (pybind11's default), so the list
// needs no lock.
struct Known {
  c10::weak_intrusive_ptr<c10::TensorImpl> tensor;
  const void* data; int64_t numel; int64_t version; int64_t largest;
};
constexpr size_t KNOWN_MAX = 16;

int64_t scan_largest(const int64_t* d, int64_t m) {
  int64_t mx = -1;
  bool neg = false;
  for (int64_t p = 0; p < m; ++p) {
    mx = std::max(mx, d[p]);
    neg |= d[p] < 0;
  }
  return neg ? std::numeric_limits<int64_t>::max() : mx;
}

int64_t largest_index(const Tensor& t) {
  const int64_t* d = t.data_ptr<int64_t>();
  const int64_t m = t.numel();
  if (t.is_inference()) return scan_largest(d, m);
  static std::vector<Known> known;
  const int64_t version = t._version();
  const c10::TensorImpl* impl = t.unsafeGetTensorImpl();
  for (const Known& k : known) {
    if (k.data == d && k.numel == m && k.version == version) {
      auto alive = k.tensor.lock();
      if (alive && alive.get() == impl) return k.largest;
    }
  }
  const int64_t largest = scan_largest(d, m);
  if (known.size() >= KNOWN_MAX) known.erase(known.begin());
  known.push_back({c10::weak_intrusive_ptr<c10::TensorImpl>(t.getIntrusivePtr()), d, m, version,
                   largest});
  return largest;
}

// Pair -> particle in [0, bound); empty: the row itself (then the rows are checked, the arrays
// may be shorter than the offsets say). Every entry is checked before any kernel reads through
// it (largest_index: once per index tensor, not once per pass); a flag set per pair inside the
// kernels' loops (an atomic, as threads share it) cost as much as the kernels' arithmetic.
struct Idx {
  Tensor t; const int64_t* d;
  Idx(const Tensor& x, int64_t n, int64_t rows = 0)
      : t(x.contiguous()), d(t.numel() ? t.data_ptr<int64_t>() : nullptr) {
    const int64_t bound = std::max<int64_t>(n, 0);
    const bool bad = d ? largest_index(t) >= bound : std::max<int64_t>(rows, 0) > bound;
    TORCH_CHECK(!bad, "pair index out of range");
  }
  int64_t at(int64_t k, int64_t p) const { return d ? d[p] : k; }
};

// spiky gradient scale: max(h - r, 0)^2 K / max(r, eps), K = -45 / (pi h^6)  (Mueller 2003, eq. 21)
template <typename T> inline T spiky(T r, T h, T K, T eps) {
  const T q = clamp_min(h - r, T(0));
  return q * q * K / clamp_min(r, eps);
}

// m W_poly6: c max(h^2 - r^2, 0)^3, c = m 315 / (64 pi h^9) (density summation, Mueller 2003 eq. 3)
Tensor poly6(Tensor offsets, Tensor r, double hh_, double c_) {
  return AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "poly6", [&] {
    using T = scalar_t;
    const T hh = hh_, c = c_;
    Vec<T> R(r);
    return row_sums<T, 1>(offsets, r, [&](int64_t, int64_t p, T* v) {
      const T d = clamp_min(hh - R[p] * R[p], T(0));
      v[0] = d * d * d * c;
    });
  });
}

// psi_b W_poly6 (Akinci 2012, eq. 6)
Tensor wall_poly6(Tensor offsets, Tensor r, Tensor bj, Tensor psi, double hh_, double c_) {
  return AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "wall_poly6", [&] {
    using T = scalar_t;
    const T hh = hh_, c = c_;
    Vec<T> R(r), PSI(psi);
    const int64_t nr = offsets.numel() - 1;   // rows
    Idx J(bj, psi.numel(), nr);
    Tensor out = row_sums<T, 1>(offsets, r, [&](int64_t k, int64_t p, T* v) {
      const T d = clamp_min(hh - R[p] * R[p], T(0));
      v[0] = d * d * d * PSI[J.at(k, p)] * c;
    });
    return out;
  });
}

// Every kernel below has the same frame (dtype dispatch, accessors, row_sums, index check):
// boilerplate by design; each differs in its per-pair lines, and a macro over the frame would
// hide the types the compiler checks.

// c (dpi_i + dpi_j) gradW_spiky(dx_ij), c = -m (Monaghan 1992, eq. 3.3). `scaled`: r holds
// each pair's spiky scale already (nodes.forces.pressure_scales), read instead of computed.
Tensor pressure(Tensor offsets, Tensor dxt, Tensor r, Tensor i, Tensor j, Tensor dpi,
                double h_, double K_, double eps_, bool scaled, double c_) {
  return AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "pressure", [&] {
    using T = scalar_t;
    const T h = h_, K = K_, eps = eps_, c = c_;
    Axes<T> D(dxt);
    Vec<T> R(r), DPI(dpi);
    const int64_t nr = offsets.numel() - 1;   // rows
    Idx I(i, dpi.numel(), nr), J(j, dpi.numel(), nr);
    if (scaled) {
      return row_sums<T, 3>(offsets, r, [&](int64_t k, int64_t p, T* v) {
        const T coef = (DPI[I.at(k, p)] + DPI[J.at(k, p)]) * R[p] * c;
        v[0] = D.a0[p] * coef; v[1] = D.a1[p] * coef; v[2] = D.a2[p] * coef;
      });
    }
    return row_sums<T, 3>(offsets, r, [&](int64_t k, int64_t p, T* v) {
      const T coef = (DPI[I.at(k, p)] + DPI[J.at(k, p)]) * spiky(R[p], h, K, eps) * c;
      v[0] = D.a0[p] * coef; v[1] = D.a1[p] * coef; v[2] = D.a2[p] * coef;
    });
  });
}

// -psi_b (dpi_i + pb_b inv) gradW_spiky(dx_ib): Akinci 2012 eq. 9 (pb empty), or with Adami's
// wall pressure (Adami, Hu & Adams 2012); `scaled` as for pressure
Tensor pressure_wall(Tensor offsets, Tensor dxt, Tensor r, Tensor bi, Tensor bj, Tensor dpi,
                     Tensor psi, Tensor pb, double inv_, double h_, double K_, double eps_,
                     bool scaled) {
  return AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "pressure_wall", [&] {
    using T = scalar_t;
    const T h = h_, K = K_, eps = eps_, inv = inv_;
    const bool adami = pb.numel() > 0;
    Axes<T> D(dxt);
    Vec<T> R(r), DPI(dpi), PSI(psi), PB(adami ? pb : r);
    const int64_t nr = offsets.numel() - 1;   // rows
    Idx I(bi, dpi.numel(), nr), J(bj, psi.numel(), nr);
    TORCH_CHECK(!adami || pb.numel() == psi.numel(), "pb and psi differ in length");
    Tensor out = row_sums<T, 3>(offsets, r, [&](int64_t k, int64_t p, T* v) {
      const int64_t b = J.at(k, p);
      T dp = DPI[I.at(k, p)];
      if (adami) dp = dp + PB[b] * inv;
      const T coef = -(dp * PSI[b] * (scaled ? R[p] : spiky(R[p], h, K, eps)));
      v[0] = D.a0[p] * coef; v[1] = D.a1[p] * coef; v[2] = D.a2[p] * coef;
    });
    return out;
  });
}

// (p_f W_bf - rho_f (a_f . dx_fb) W_bf, W_bf): numerator and weight of Adami's wall pressure
// (Adami, Hu & Adams 2012, eq. 27), rows: wall samples, W: poly6 with c = 315 / (64 pi h^9)
Tensor wall_pressure(Tensor offsets, Tensor dxt, Tensor r, Tensor bi, Tensor pres, Tensor rho,
                     Tensor at, double hh_, double c_) {
  return AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "wall_pressure", [&] {
    using T = scalar_t;
    const T hh = hh_, c = c_;
    Axes<T> D(dxt), A(at);
    Vec<T> R(r), P(pres), RHO(rho);
    const int64_t nr = offsets.numel() - 1;   // rows
    Idx I(bi, std::min({pres.numel(), rho.numel(), at.size(1)}), nr);
    Tensor out = row_sums<T, 2>(offsets, r, [&](int64_t k, int64_t p, T* v) {
      const int64_t f = I.at(k, p);
      const T d = clamp_min(hh - R[p] * R[p], T(0));
      const T w = d * d * d * c;
      const T head = (A.a0[f] * D.a0[p] + A.a1[f] * D.a1[p] + A.a2[f] * D.a2[p]) * RHO[f];
      v[0] = (P[f] - head) * w;
      v[1] = w;
    });
    return out;
  });
}

// The same sums over pairs in any order (the fluid-wall pairs are sorted by fluid particle, not
// by wall sample): one serial pass in pair order, accumulating into o[2 b], o[2 b + 1] (zeroed
// by the caller) as index_add_ does. Shared by wall_pressure_scatter and dfsph_update.
template <typename T>
void wall_pressure_sums(int64_t np, const Idx& I, const Idx& B, const Axes<T>& D, const Vec<T>& R,
                        const Axes<T>& A, const T* P, const Vec<T>& RHO, T hh, T c, T* o) {
  for (int64_t p = 0; p < np; ++p) {
    const int64_t f = I.at(0, p), b = B.at(0, p);
    const T d = clamp_min(hh - R[p] * R[p], T(0));
    const T w = d * d * d * c;
    const T head = (A.a0[f] * D.a0[p] + A.a1[f] * D.a1[p] + A.a2[f] * D.a2[p]) * RHO[f];
    o[2 * b] = o[2 * b] + (P[f] - head) * w;
    o[2 * b + 1] = o[2 * b + 1] + w;
  }
}

Tensor wall_pressure_scatter(Tensor dxt, Tensor r, Tensor bi, Tensor bj, Tensor pres, Tensor rho,
                             Tensor at, int64_t m, double hh_, double c_) {
  return AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "wall_pressure_scatter", [&] {
    using T = scalar_t;
    Axes<T> D(dxt), A(at);
    Vec<T> R(r), P(pres), RHO(rho);
    Idx I(bi, std::min({pres.numel(), rho.numel(), at.size(1)})), B(bj, m);
    Tensor out = torch::zeros({m, 2}, r.options());
    wall_pressure_sums<T>(r.numel(), I, B, D, R, A, P.d, RHO, hh_, c_, out.data_ptr<T>());
    return out;
  });
}

// c / rho_j (v_ij . x_ij) / (r^2 + 0.01 h^2) gradW_spiky, c = 10 nu m (Monaghan 2005, eq. 6.9)
Tensor artificial(Tensor offsets, Tensor dxt, Tensor r, Tensor i, Tensor j, Tensor vt,
                  Tensor rho, double h_, double K_, double eps_, double hh01_, double c_) {
  return AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "artificial", [&] {
    using T = scalar_t;
    const T h = h_, K = K_, eps = eps_, hh01 = hh01_, c = c_;
    Axes<T> D(dxt), V(vt);
    Vec<T> R(r), RHO(rho);
    const int64_t nr = offsets.numel() - 1;   // rows
    Idx I(i, vt.size(1), nr), J(j, std::min(vt.size(1), rho.numel()), nr);
    Tensor out = row_sums<T, 3>(offsets, r, [&](int64_t k, int64_t p, T* v) {
      const int64_t a = I.at(k, p), b = J.at(k, p);
      const T rp = R[p];
      const T vdotx = (V.a0[a] - V.a0[b]) * D.a0[p] + (V.a1[a] - V.a1[b]) * D.a1[p]
                      + (V.a2[a] - V.a2[b]) * D.a2[p];
      const T coef = vdotx * spiky(rp, h, K, eps) / (RHO[b] * (rp * rp + hh01)) * c;
      v[0] = D.a0[p] * coef; v[1] = D.a1[p] * coef; v[2] = D.a2[p] * coef;
    });
    return out;
  });
}

// psi_b c (v_i . x_ib) / (r^2 + 0.01 h^2) gradW_spiky, c = 10 nu_b / rho0 (its wall term)
Tensor artificial_wall(Tensor offsets, Tensor dxt, Tensor r, Tensor bi, Tensor bj, Tensor vt,
                       Tensor psi, double h_, double K_, double eps_, double hh01_, double c_) {
  return AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "artificial_wall", [&] {
    using T = scalar_t;
    const T h = h_, K = K_, eps = eps_, hh01 = hh01_, c = c_;
    Axes<T> D(dxt), V(vt);
    Vec<T> R(r), PSI(psi);
    const int64_t nr = offsets.numel() - 1;   // rows
    Idx I(bi, vt.size(1), nr), J(bj, psi.numel(), nr);
    Tensor out = row_sums<T, 3>(offsets, r, [&](int64_t k, int64_t p, T* v) {
      const int64_t a = I.at(k, p);
      const T rp = R[p];
      const T vdotx = V.a0[a] * D.a0[p] + V.a1[a] * D.a1[p] + V.a2[a] * D.a2[p];
      const T coef = PSI[J.at(k, p)] * vdotx / (rp * rp + hh01) * spiky(rp, h, K, eps) * c;
      v[0] = D.a0[p] * coef; v[1] = D.a1[p] * coef; v[2] = D.a2[p] * coef;
    });
    return out;
  });
}

// m / rho_j lap W_visc(r) (v_j - v_i), c = m 45 / (pi h^6) (Mueller 2003, eq. 14)
Tensor laplacian(Tensor offsets, Tensor r, Tensor i, Tensor j, Tensor vt, Tensor rho, double h_,
                 double c_) {
  return AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "laplacian", [&] {
    using T = scalar_t;
    const T h = h_, c = c_;
    Axes<T> V(vt);
    Vec<T> R(r), RHO(rho);
    const int64_t nr = offsets.numel() - 1;   // rows
    Idx I(i, vt.size(1), nr), J(j, std::min(vt.size(1), rho.numel()), nr);
    Tensor out = row_sums<T, 3>(offsets, r, [&](int64_t k, int64_t p, T* v) {
      const int64_t a = I.at(k, p), b = J.at(k, p);
      const T w = clamp_min(h - R[p], T(0)) * c / RHO[b];
      v[0] = (V.a0[b] - V.a0[a]) * w; v[1] = (V.a1[b] - V.a1[a]) * w;
      v[2] = (V.a2[b] - V.a2[a]) * w;
    });
    return out;
  });
}

// c_p ((v_i - v_j) . dx_p), c_p = m gradW_poly6 scale per pair: the continuity equation's
// density rate (Bender & Koschier 2017, sec. 3); `wall`: c_p (v_i . dx_p), the wall samples at rest
Tensor continuity(Tensor offsets, Tensor dxt, Tensor c, Tensor i, Tensor j, Tensor vt, bool wall) {
  return AT_DISPATCH_FLOATING_TYPES(c.scalar_type(), "continuity", [&] {
    using T = scalar_t;
    Axes<T> D(dxt), V(vt);
    Vec<T> C(c);
    const int64_t nr = offsets.numel() - 1;   // rows
    Idx I(i, vt.size(1), nr), J(wall ? i : j, vt.size(1), nr);
    // three loops, not one with per-pair branches: the hottest kernel of DFSPH's iterations
    if (wall) {
      return row_sums<T, 1>(offsets, c, [&](int64_t k, int64_t p, T* v) {
        const int64_t a = I.at(k, p);
        v[0] = C[p] * (V.a0[a] * D.a0[p] + V.a1[a] * D.a1[p] + V.a2[a] * D.a2[p]);
      });
    }
    if (!I.d) {    // the receiving particle is the row
      TORCH_CHECK(J.d || c.numel() == 0, "continuity: no pair index j");
      return row_sums<T, 1>(offsets, c, [&](int64_t k, int64_t p, T* v) {
        const int64_t b = J.d[p];
        v[0] = C[p] * ((V.a0[k] - V.a0[b]) * D.a0[p] + (V.a1[k] - V.a1[b]) * D.a1[p]
                       + (V.a2[k] - V.a2[b]) * D.a2[p]);
      });
    }
    return row_sums<T, 1>(offsets, c, [&](int64_t k, int64_t p, T* v) {
      const int64_t a = I.at(k, p), b = J.at(k, p);
      v[0] = C[p] * ((V.a0[a] - V.a0[b]) * D.a0[p] + (V.a1[a] - V.a1[b]) * D.a1[p]
                     + (V.a2[a] - V.a2[b]) * D.a2[p]);
    });
  });
}

// (dx c1, dx c2, c1 c2 r r) per pair: the gradient sums of DFSPH's factor alpha (Bender &
// Koschier 2017, eq. 11), c1 = m gradW_poly6 / dx, c2 = m gradW_spiky / dx
Tensor alpha_sums(Tensor offsets, Tensor dxt, Tensor c1, Tensor c2, Tensor r) {
  return AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "alpha_sums", [&] {
    using T = scalar_t;
    Axes<T> D(dxt);
    Vec<T> C1(c1), C2(c2), R(r);
    TORCH_CHECK(c1.numel() == r.numel() && c2.numel() == r.numel(), "per-pair lengths differ");
    return row_sums<T, 7>(offsets, r, [&](int64_t, int64_t p, T* v) {
      const T a = C1[p], b = C2[p];
      v[0] = D.a0[p] * a; v[1] = D.a1[p] * a; v[2] = D.a2[p] * a;
      v[3] = D.a0[p] * b; v[4] = D.a1[p] * b; v[5] = D.a2[p] * b;
      v[6] = a * b * R[p] * R[p];
    });
  });
}

// Per-pair kernel factors, elementwise, in the operation order of their torch rules (then
// `factor *` that, when has_factor): rule 0, kernels.poly6_grad_scale: c d d, d = max(h^2 - r^2,
// 0); rule 1, kernels.spiky_grad_scale: c q q / max(r, eps); rule 2, forces._spiky:
// q q c / max(r, eps), q = max(h - r, 0).
template <typename T>
inline T scale_of(int64_t rule, T x, T h, T hh, T c, T eps) {
  if (rule == 0) {
    const T d = clamp_min(hh - x * x, T(0));
    return c * d * d;
  }
  const T q = clamp_min(h - x, T(0));
  return rule == 1 ? c * q * q / clamp_min(x, eps) : q * q * c / clamp_min(x, eps);
}

Tensor pair_scale(Tensor r, int64_t rule, double h_, double c_, double eps_, bool has_factor,
                  double factor_) {
  TORCH_CHECK(r.dim() == 1 && rule >= 0 && rule <= 2, "pair_scale: (P,) distances, rule 0-2");
  Tensor rc = r.contiguous();
  Tensor out = torch::empty_like(rc);
  AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "pair_scale", [&] {
    using T = scalar_t;
    const T h = h_, hh = h_ * h_, c = c_, eps = eps_, f = factor_;
    const T* R = rc.data_ptr<T>();
    T* o = out.data_ptr<T>();
    at::parallel_for(0, rc.numel(), 4096, [&](int64_t p0, int64_t p1) {
      for (int64_t p = p0; p < p1; ++p) {
        const T s = scale_of(rule, R[p], h, hh, c, eps);
        o[p] = has_factor ? f * s : s;
      }
    });
  });
  return out;
}

// The (n + 1,) run offsets of a sorted int64 index with values in [0, n): offsets[k] is the
// first position whose value is at least k (torch.searchsorted's left bound, in one pass over
// the index instead of a binary search per row). An empty tensor when the index is not sorted
// or out of range: the caller then searches as before.
Tensor row_offsets(Tensor index, int64_t n) {
  TORCH_CHECK(index.dim() == 1 && index.scalar_type() == torch::kInt64 && n >= 0,
              "row_offsets: (P,) int64 and n >= 0");
  Tensor idx = index.contiguous();
  const int64_t P = idx.numel();
  const int64_t* d = idx.data_ptr<int64_t>();
  Tensor out = torch::empty({n + 1}, idx.options());
  int64_t* o = out.data_ptr<int64_t>();
  int64_t k = 0;
  for (int64_t p = 0; p < P; ++p) {
    const int64_t v = d[p];
    if (v < 0 || v >= n || (p && v < d[p - 1])) return idx.slice(0, 0, 0);
    while (k <= v) o[k++] = p;
  }
  while (k <= n) o[k++] = P;
  return out;
}

// dx = xa[a] - xb[b] stored as (3, P) rows, r = sqrt((dx^2 + dy^2) + dz^2)
std::vector<Tensor> geometry(Tensor xa, Tensor a, Tensor xb, Tensor b) {
  TORCH_CHECK(xa.dim() == 2 && xa.size(1) == 3 && xb.dim() == 2 && xb.size(1) == 3,
              "positions: (N, 3)");
  TORCH_CHECK(a.numel() == b.numel(), "index lengths differ");
  const int64_t P = a.numel();
  Tensor dxt = torch::empty({3, P}, xa.options());
  Tensor r = torch::empty({P}, xa.options());
  AT_DISPATCH_FLOATING_TYPES(xa.scalar_type(), "geometry", [&] {
    using T = scalar_t;
    Vec<T> XA(xa), XB(xb);
    Idx A(a, xa.size(0)), B(b, xb.size(0));
    T* d0 = dxt.data_ptr<T>();
    T* d1 = d0 + P;
    T* d2 = d1 + P;
    T* rr = r.data_ptr<T>();
    at::parallel_for(0, P, 4096, [&](int64_t p0, int64_t p1) {
      for (int64_t p = p0; p < p1; ++p) {
        const T* u = XA.d + 3 * A.at(0, p);
        const T* w = XB.d + 3 * B.at(0, p);
        const T x = u[0] - w[0], y = u[1] - w[1], z = u[2] - w[2];
        d0[p] = x; d1[p] = y; d2[p] = z;
        rr[p] = std::sqrt(x * x + y * y + z * z);
      }
    });
  });
  return {dxt, r};
}

// One relaxed Jacobi iteration of DFSPH (nodes/dfsph.py, Bender & Koschier 2017, Algs. 2-3) in
// two calls, each the arithmetic of the torch composition it replaces, operation by operation
// and in its order (so bit for bit its result): the rows are the fluid particles (the pairs
// sorted by receiving particle), `woff` empty when there are no wall pairs.
//
// dfsph_residual: the continuity equation's density rate d = sum_j c_ij (v_i - v_j) . dx_ij
// (+ sum_b c_ib v_i . dx_ib), then r = (rho + d dt) - rho0 (`density`) or d dt.
// The fused calls' arguments, checked before any loop reads through them (the composition's
// passes are checked the same way in Python, native_pairs.row_sums): CPU tensors, the floats
// of one dtype, offsets (n + 1,) int64 from 0 and not decreasing, and every per-pair array as
// long as its offsets say.
void check_rows(const Tensor& off, int64_t n, std::initializer_list<const Tensor*> pair,
                const char* what) {
  TORCH_CHECK(off.device().is_cpu() && off.scalar_type() == torch::kInt64 && off.dim() == 1 &&
                  off.numel() == n + 1 && off.is_contiguous(),
              what, ": offsets must be a contiguous (n + 1,) int64 CPU tensor");
  const int64_t* o = off.data_ptr<int64_t>();
  TORCH_CHECK(o[0] == 0, what, ": offsets must start at 0");
  for (int64_t k = 0; k < n; ++k) TORCH_CHECK(o[k] <= o[k + 1], what, ": offsets decrease");
  for (const Tensor* t : pair)
    TORCH_CHECK(t->device().is_cpu() && t->dim() >= 1 && t->size(-1) == o[n], what,
                ": a per-pair array is not as long as its offsets say (", o[n], " pairs)");
}

void check_floats(std::initializer_list<const Tensor*> ts, const char* what) {
  const auto dtype = (*ts.begin())->scalar_type();
  for (const Tensor* t : ts)
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == dtype, what,
                ": the float tensors must be CPU tensors of one dtype");
}

Tensor dfsph_residual(Tensor off, Tensor dxt, Tensor c, Tensor j, Tensor woff, Tensor bdxt,
                      Tensor cb, Tensor vt, Tensor rho, double dt_, double rho0_, bool density) {
  const bool walls = woff.numel() > 0;
  const int64_t n = rho.numel();
  check_rows(off, n, {&dxt, &c, &j}, "dfsph_residual");
  if (walls) check_rows(woff, n, {&bdxt, &cb}, "dfsph_residual (walls)");
  TORCH_CHECK(vt.dim() == 2 && vt.size(0) == 3 && vt.size(1) == n,
              "dfsph_residual: velocities must be (3, n) rows");
  check_floats({&dxt, &c, &vt, &rho}, "dfsph_residual");
  if (walls) check_floats({&dxt, &bdxt, &cb}, "dfsph_residual");
  Tensor d = continuity(off, dxt, c, j.slice(0, 0, 0), j, vt, false);
  if (walls) d = d + continuity(woff, bdxt, cb, j.slice(0, 0, 0), j.slice(0, 0, 0), vt, true);
  return AT_DISPATCH_FLOATING_TYPES(c.scalar_type(), "dfsph_residual", [&] {
    using T = scalar_t;
    const T dt = dt_, rho0 = rho0_;
    Tensor out = torch::empty_like(d);
    const T* dd = d.data_ptr<T>();
    Vec<T> RHO(rho);
    T* o = out.data_ptr<T>();
    at::parallel_for(0, n, 4096, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k) {
        const T rate = dd[k] * dt;
        o[k] = density ? (RHO[k] + rate) - rho0 : rate;
      }
    });
    return out;
  });
}

// dfsph_update: kappa' = max(kappa + gain r, 0), p = kappa' rho, dpi = p k / (rho rho); the
// pressure acceleration a = -m sum_j (dpi_i + dpi_j) s_ij dx_ij (s: the step's spiky scales)
// plus, with walls, Adami's wall pressure p_b extrapolated with the acceleration rows `at`
// (accumulated over the wall pairs in pair order, as index_add_ does) and the wall term
// -sum_b psi_b (dpi_i + p_b inv) s_ib dx_ib; then v = v_base + a dt. Returns (v, kappa').
std::vector<Tensor> dfsph_update(Tensor off, Tensor dxt, Tensor s, Tensor j, Tensor woff,
                                 Tensor bdxt, Tensor bs, Tensor br, Tensor bi, Tensor bj,
                                 Tensor psi, Tensor kappa, Tensor gain, Tensor r, Tensor rho,
                                 Tensor at, Tensor v_base, double k_, double c_, double inv_,
                                 double hh_, double cw_, double dt_) {
  const bool walls = woff.numel() > 0;
  const int64_t n = kappa.numel();
  TORCH_CHECK(gain.numel() == n && r.numel() == n && rho.numel() == n && v_base.dim() == 2 &&
                  v_base.size(0) == n && v_base.size(1) == 3 && at.dim() == 2 &&
                  at.size(0) == 3 && at.size(1) == n,
              "dfsph_update: per-particle lengths differ");
  check_rows(off, n, {&dxt, &s, &j}, "dfsph_update");
  check_floats({&dxt, &s, &kappa, &gain, &r, &rho, &at, &v_base}, "dfsph_update");
  if (walls) {
    check_rows(woff, n, {&bdxt, &bs, &br, &bi, &bj}, "dfsph_update (walls)");
    TORCH_CHECK(psi.dim() == 1, "dfsph_update: psi must be (m,)");
    check_floats({&dxt, &bdxt, &bs, &br, &psi}, "dfsph_update");
  }
  Tensor kap = torch::empty_like(kappa), dpi = torch::empty_like(kappa),
         pres = torch::empty_like(kappa);
  Tensor v = torch::empty({n, 3}, v_base.options());
  AT_DISPATCH_FLOATING_TYPES(kappa.scalar_type(), "dfsph_update", [&] {
    using T = scalar_t;
    const T kn = k_, c = c_, inv = inv_, hh = hh_, cw = cw_, dt = dt_;
    Vec<T> KA(kappa), G(gain), RR(r), RHO(rho), S(s);
    T* ko = kap.data_ptr<T>();
    T* po = dpi.data_ptr<T>();
    T* pr = pres.data_ptr<T>();
    at::parallel_for(0, n, 4096, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k) {
        const T kk = clamp_min(KA[k] + G[k] * RR[k], T(0));
        ko[k] = kk;
        pr[k] = kk * RHO[k];
        po[k] = pr[k] * kn / (RHO[k] * RHO[k]);
      }
    });
    // Adami's wall pressure p_b from the new pressures (p = kappa' rho)
    std::vector<T> pb;
    Axes<T> D(dxt);
    Idx J(j, n, n);
    const int64_t* o = off.data_ptr<int64_t>();
    const T* DP = po;
    Axes<T> BD(walls ? bdxt : dxt);
    Vec<T> BS(walls ? bs : s), PSI(walls ? psi : s);
    Idx BJ(walls ? bj : j, walls ? psi.numel() : n, n);
    const int64_t* wo = walls ? woff.data_ptr<int64_t>() : nullptr;
    if (walls) {
      const int64_t m = psi.numel();
      Axes<T> A(at);
      Vec<T> BR(br);
      Idx BI(bi, n);
      std::vector<T> sums(2 * m, T(0));            // (numerator, weight) per wall sample
      wall_pressure_sums<T>(br.numel(), BI, BJ, BD, BR, A, pr, RHO, hh, cw, sums.data());
      pb.resize(m);
      for (int64_t b = 0; b < m; ++b)
        pb[b] = clamp_min(sums[2 * b] / clamp_min(sums[2 * b + 1], T(1e-30)), T(0));
    }
    const Tensor vbc = v_base.contiguous();
    const T* vb = vbc.data_ptr<T>();
    T* vo = v.data_ptr<T>();
    at::parallel_for(0, n, GRAIN, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k) {
        T a[3] = {T(0), T(0), T(0)};
        for (int64_t p = o[k]; p < o[k + 1]; ++p) {
          const T coef = (DP[k] + DP[J.d[p]]) * S[p] * c;
          a[0] = a[0] + D.a0[p] * coef; a[1] = a[1] + D.a1[p] * coef;
          a[2] = a[2] + D.a2[p] * coef;
        }
        if (walls) {
          T w[3] = {T(0), T(0), T(0)};
          for (int64_t p = wo[k]; p < wo[k + 1]; ++p) {
            const int64_t b = BJ.d[p];
            const T coef = -((DP[k] + pb[b] * inv) * PSI[b] * BS[p]);
            w[0] = w[0] + BD.a0[p] * coef; w[1] = w[1] + BD.a1[p] * coef;
            w[2] = w[2] + BD.a2[p] * coef;
          }
          for (int q = 0; q < 3; ++q) a[q] = a[q] + w[q];
        }
        for (int q = 0; q < 3; ++q) vo[3 * k + q] = vb[3 * k + q] + a[q] * dt;
      }
    });
  });
  return {v, kap};
}

// dfsph_alpha: DFSPH's factor alpha_i = rho_i / max(|sum_j cp dx + sum_b cb dx| . |sum_j cs dx
// + sum_b cbs dx| + sum_j cp cs r^2, floor) (Bender & Koschier 2017, eq. 11; nodes/dfsph.py,
// PairGradients.alpha, which this is operation by operation): cp, cb the poly6 gradient
// factors of the step, cs = (m kn) spiky(r) and cbs = (psi kn) spiky(r_b) (`c`, `eps`: the
// spiky rule's constants), the row sums in pair order, the wall sums added per component and
// the wall pairs' diagonal term left out, as the composition does.
Tensor dfsph_alpha(Tensor off, Tensor dxt, Tensor r, Tensor cp, Tensor woff, Tensor bdxt,
                   Tensor br, Tensor cb, Tensor psi, Tensor rho, double h_, double c_,
                   double eps_, double mkn_, double kn_, double floor_) {
  const bool walls = woff.numel() > 0;
  const int64_t n = rho.numel();
  check_rows(off, n, {&dxt, &r, &cp}, "dfsph_alpha");
  check_floats({&dxt, &r, &cp, &rho}, "dfsph_alpha");
  if (walls) {
    check_rows(woff, n, {&bdxt, &br, &cb, &psi}, "dfsph_alpha (walls)");
    check_floats({&dxt, &bdxt, &br, &cb, &psi}, "dfsph_alpha");
  }
  Tensor out = torch::empty_like(rho);
  AT_DISPATCH_FLOATING_TYPES(rho.scalar_type(), "dfsph_alpha", [&] {
    using T = scalar_t;
    const T h = h_, hh = h_ * h_, c = c_, eps = eps_, mkn = mkn_, kn = kn_, fl = floor_;
    Axes<T> D(dxt), BD(walls ? bdxt : dxt);
    Vec<T> R(r), CP(cp), BR(walls ? br : r), CB(walls ? cb : cp), PSI(walls ? psi : r),
        RHO(rho);
    const int64_t* o = off.data_ptr<int64_t>();
    const int64_t* wo = walls ? woff.data_ptr<int64_t>() : nullptr;
    T* a = out.data_ptr<T>();
    at::parallel_for(0, n, GRAIN, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k) {
        T f[7] = {T(0), T(0), T(0), T(0), T(0), T(0), T(0)};
        for (int64_t p = o[k]; p < o[k + 1]; ++p) {
          const T x = CP[p], y = mkn * scale_of(int64_t(1), R[p], h, hh, c, eps);
          f[0] = f[0] + D.a0[p] * x; f[1] = f[1] + D.a1[p] * x; f[2] = f[2] + D.a2[p] * x;
          f[3] = f[3] + D.a0[p] * y; f[4] = f[4] + D.a1[p] * y; f[5] = f[5] + D.a2[p] * y;
          f[6] = f[6] + x * y * R[p] * R[p];
        }
        if (walls) {
          T w[6] = {T(0), T(0), T(0), T(0), T(0), T(0)};
          for (int64_t p = wo[k]; p < wo[k + 1]; ++p) {
            const T x = CB[p], y = PSI[p] * kn * scale_of(int64_t(1), BR[p], h, hh, c, eps);
            w[0] = w[0] + BD.a0[p] * x; w[1] = w[1] + BD.a1[p] * x;
            w[2] = w[2] + BD.a2[p] * x; w[3] = w[3] + BD.a0[p] * y;
            w[4] = w[4] + BD.a1[p] * y; w[5] = w[5] + BD.a2[p] * y;
          }
          for (int q = 0; q < 6; ++q) f[q] = f[q] + w[q];
        }
        const T den = f[0] * f[3] + f[1] * f[4] + f[2] * f[5] + f[6];
        a[k] = RHO[k] / clamp_min(den, fl);
      }
    });
  });
  return out;
}

// (3, n) rows of an (n, 3) tensor, contiguous: the values of nodes.pairs.axis_rows (a copy).
Tensor rows_of(const Tensor& v) {
  TORCH_CHECK(v.device().is_cpu() && v.dim() == 2 && v.size(1) == 3,
              "dfsph_solve: velocities must be (n, 3) CPU tensors");
  const Tensor c = v.contiguous();
  const int64_t n = c.size(0);
  Tensor out = torch::empty({3, n}, c.options());
  AT_DISPATCH_FLOATING_TYPES(c.scalar_type(), "rows_of", [&] {
    const scalar_t* a = c.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    for (int64_t k = 0; k < n; ++k)
      for (int q = 0; q < 3; ++q) o[q * n + k] = a[3 * k + q];
  });
  return out;
}

// (mean, max) of max(r, 0) / rho0: nodes.solvers.compression_errors, by the same ATen
// operations (so the same values, read once each).
std::pair<double, double> compression_errors(const Tensor& r, double rho0) {
  if (r.numel() == 0) return {0.0, 0.0};
  const Tensor e = r.clamp_min(0.0) / rho0;
  return {e.mean().item<double>(), e.max().item<double>()};
}

// dfsph_solve: a whole relaxed Jacobi solve of nodes/dfsph_jacobi.py in one call, the loop of
// solve_divergence (`density` false, `check_from` 0) or solve_density (`density` true,
// `check_from` = min(min_iterations, max_iterations)) with dfsph_residual and dfsph_update for
// its iterations: from v = v_base and kappa = 0, r = residual(v); from iteration `check_from`
// on, the errors of r are read, the best iterate (the lowest mean) kept, and the solve stops
// at that best iterate where the max exceeds `diverging` times the first max read
// (dfsph_jacobi.Best; `diverging` None: never), or at the current one where the mean is under
// `eta` or `max_iterations` are done; else (v, kappa) = update(kappa, gain, r, ...) from v_base.
// Returns (v, kappa, iterations, first mean, first max, mean, max), bit for bit the loop's.
std::tuple<Tensor, Tensor, int64_t, double, double, double, double> dfsph_solve(
    Tensor off, Tensor dxt, Tensor cp, Tensor s, Tensor j, Tensor woff, Tensor bdxt, Tensor cb,
    Tensor bs, Tensor br, Tensor bi, Tensor bj, Tensor psi, Tensor gain, Tensor rho, Tensor at,
    Tensor v_base, double k_, double c_, double inv_, double hh_, double cw_, double dt,
    double rho0, bool density, double eta, int64_t check_from, int64_t max_iterations,
    std::optional<double> diverging) {
  Tensor v = v_base, kappa = torch::zeros_like(rho), best_v, best_kappa;
  double first[2] = {0, 0}, best[2] = {0, 0};
  bool read = false;
  for (int64_t k = 0;; ++k) {
    const Tensor r = dfsph_residual(off, dxt, cp, j, woff, bdxt, cb, rows_of(v), rho, dt, rho0,
                                    density);
    if (k >= check_from) {
      const auto err = compression_errors(r, rho0);
      if (!read) first[0] = err.first, first[1] = err.second;
      if (!read || err.first < best[0]) {
        best[0] = err.first, best[1] = err.second;
        best_v = v, best_kappa = kappa;
      }
      read = true;
      if (diverging && !(err.second <= *diverging * first[1]))     // NaN too
        return {best_v, best_kappa, k, first[0], first[1], best[0], best[1]};
      if (k >= max_iterations || err.first < eta)
        return {v, kappa, k, first[0], first[1], err.first, err.second};
    }
    auto next = dfsph_update(off, dxt, s, j, woff, bdxt, bs, br, bi, bj, psi, kappa, gain, r,
                             rho, at, v_base, k_, c_, inv_, hh_, cw_, dt);
    v = next[0];
    kappa = next[1];
  }
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("poly6", &poly6);
  m.def("wall_poly6", &wall_poly6);
  m.def("pressure", &pressure);
  m.def("pressure_wall", &pressure_wall);
  m.def("wall_pressure", &wall_pressure);
  m.def("wall_pressure_scatter", &wall_pressure_scatter);
  m.def("artificial", &artificial);
  m.def("artificial_wall", &artificial_wall);
  m.def("laplacian", &laplacian);
  m.def("continuity", &continuity);
  m.def("alpha_sums", &alpha_sums);
  m.def("pair_scale", &pair_scale);
  m.def("row_offsets", &row_offsets);
  m.def("geometry", &geometry);
  m.def("dfsph_residual", &dfsph_residual);
  m.def("dfsph_update", &dfsph_update);
  m.def("dfsph_alpha", &dfsph_alpha);
  m.def("dfsph_solve", &dfsph_solve);
}
