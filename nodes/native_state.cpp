// Native CPU kernels of the whole-state operations of a step (nodes/state_ops.py): the
// symplectic Euler update of the velocities and positions (nodes/integrators.py) and the
// maxima the step's checks read back (the CFL step's largest speed and acceleration,
// nodes/timestep.py; the integrator's blow-up test; the Verlet list's displacement,
// nodes/types.py), each one pass over the particles instead of three to eight small tensor
// operations and their temporaries.
//
// The arithmetic is the torch composition's, operation by operation, in the tensors' own
// precision, built without fused multiply-adds (native_build.CFLAGS):
//   advance:  v' = v + (T)dt * a, x' = x + (T)dt * v' (torch's multiply by a Python float
//             rounds the scalar to the tensor's dtype first);
//   maxima:   a row's squared norm (a0 * a0 + a1 * a1) + a2 * a2, as (t * t).sum(-1) sums
//             the three products in order; a squared distance the same over a - b (torch's
//             ** 2 is the product d * d); the largest absolute value. A maximum is exact in
//             any order, so the values are the composition's bit for bit at any thread count
//             (tests/test_native_state.py), and a NaN anywhere makes the maximum NaN, as
//             torch.max does (the checks stop the run there).
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <cmath>
#include <cstdint>
#include <limits>
#include <optional>
#include <tuple>
#include <vector>

namespace {

using torch::Tensor;

constexpr int64_t GRAIN = 8192;   // rows a thread takes at least (torch's grain: 32768 values)

void check_rows(const Tensor& t, const Tensor& like, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == like.scalar_type(), name,
              ": a CPU tensor of the first tensor's dtype");
  TORCH_CHECK(t.dim() == 2 && t.size(1) == 3 && t.size(0) == like.size(0), name, ": (N, 3)");
  TORCH_CHECK(t.is_contiguous(), name, ": contiguous");
}

// the larger of m and v, NaN once either is NaN (torch.max propagates NaN)
template <typename T> inline T nan_max(T m, T v) { return (v > m || std::isnan(v)) ? v : m; }

// max over rows of f(row) (f >= 0 or NaN); 0 for no rows (the callers ask only where there
// are particles)
template <typename T, typename F>
double max_over_rows(int64_t n, F f) {
  const T result = at::parallel_reduce(
      0, n, GRAIN, T(0),
      [&](int64_t b, int64_t e, T m) {
        for (int64_t p = b; p < e && !std::isnan(m); ++p) m = nan_max(m, f(p));
        return m;
      },
      [](T a, T b) { return nan_max(a, b); });
  return static_cast<double>(result);
}

template <typename T>
double max_sq_norm(const Tensor& t) {
  const T* a = t.data_ptr<T>();
  return max_over_rows<T>(t.size(0), [a](int64_t p) {
    const T* r = a + 3 * p;
    return (r[0] * r[0] + r[1] * r[1]) + r[2] * r[2];
  });
}

template <typename T>
double max_sq_distance(const Tensor& x, const Tensor& y) {
  const T* a = x.data_ptr<T>();
  const T* b = y.data_ptr<T>();
  return max_over_rows<T>(x.size(0), [a, b](int64_t p) {
    const T d0 = a[3 * p] - b[3 * p], d1 = a[3 * p + 1] - b[3 * p + 1],
            d2 = a[3 * p + 2] - b[3 * p + 2];
    return (d0 * d0 + d1 * d1) + d2 * d2;
  });
}

template <typename T>
double max_abs(const Tensor& t) {
  const T* a = t.data_ptr<T>();
  return max_over_rows<T>(t.size(0), [a](int64_t p) {
    const T* r = a + 3 * p;
    return nan_max(nan_max(std::abs(r[0]), std::abs(r[1])), std::abs(r[2]));
  });
}

// [max_i |t_i|^2 for t in norms] + [max_i |a_i - b_i|^2 if a distance is asked]
//   + [max |t| for t in absolute]: what nodes/state_ops.maxima returns, in that order
std::vector<double> maxima(std::vector<Tensor> norms, std::optional<Tensor> dist_a,
                           std::optional<Tensor> dist_b, std::vector<Tensor> absolute) {
  std::vector<const Tensor*> all;
  for (const auto& t : norms) all.push_back(&t);
  TORCH_CHECK(dist_a.has_value() == dist_b.has_value(), "maxima: both distance tensors or none");
  if (dist_a) {
    all.push_back(&*dist_a);
    all.push_back(&*dist_b);
  }
  for (const auto& t : absolute) all.push_back(&t);
  TORCH_CHECK(!all.empty(), "maxima: no tensor");
  const Tensor& like = *all[0];
  TORCH_CHECK(like.is_floating_point(), "maxima: float32 or float64");
  for (const Tensor* t : all) check_rows(*t, like, "maxima");
  std::vector<double> out;
  AT_DISPATCH_FLOATING_TYPES(like.scalar_type(), "maxima", [&] {
    for (const auto& t : norms) out.push_back(max_sq_norm<scalar_t>(t));
    if (dist_a) out.push_back(max_sq_distance<scalar_t>(*dist_a, *dist_b));
    for (const auto& t : absolute) out.push_back(max_abs<scalar_t>(t));
  });
  return out;
}

// symplectic Euler: (x + dt v', v') with v' = v + dt a, each particle on its own
std::tuple<Tensor, Tensor> advance(Tensor x, Tensor v, Tensor a, double dt) {
  TORCH_CHECK(x.is_floating_point(), "advance: float32 or float64");
  check_rows(x, x, "x");
  check_rows(v, x, "v");
  check_rows(a, x, "a");
  Tensor xo = torch::empty_like(x), vo = torch::empty_like(v);
  const int64_t n = 3 * x.size(0);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "advance", [&] {
    const scalar_t d = static_cast<scalar_t>(dt);
    const scalar_t* X = x.data_ptr<scalar_t>();
    const scalar_t* V = v.data_ptr<scalar_t>();
    const scalar_t* A = a.data_ptr<scalar_t>();
    scalar_t* XO = xo.data_ptr<scalar_t>();
    scalar_t* VO = vo.data_ptr<scalar_t>();
    at::parallel_for(0, n, 3 * GRAIN, [&](int64_t b, int64_t e) {
      for (int64_t k = b; k < e; ++k) {
        const scalar_t dv = d * A[k];
        const scalar_t vk = V[k] + dv;
        const scalar_t dx = d * vk;
        VO[k] = vk;
        XO[k] = X[k] + dx;
      }
    });
  });
  return {xo, vo};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("maxima", &maxima);
  m.def("advance", &advance);
}
