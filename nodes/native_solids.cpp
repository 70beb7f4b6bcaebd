// Native CPU kernels of the box solids' collisions (nodes/solids.py): the tank's clamp
// (BoxContainer.collide, clamp_to_box) and the obstacle's slab test (BoxSolid.collide), each
// one pass over the particles on torch's threads instead of some forty small tensor
// operations and two to three host reads a solid, a step.
//
// The arithmetic is the torch body's, operation by operation, in the tensors' own precision
// (float32 or float64), built without fused multiply-adds (native_build.CFLAGS): the same
// comparisons, the same quotients (lo - x0) / d, the same entry point x0 + t d, the same
// first-index ties of torch.max and torch.argmin, the same clamps (clamp_min(v, 0) keeps a
// -0 and a NaN, as torch's does), the normal velocity summed from +0 over the three axes as
// torch's sum is. Every particle's result depends on its own inputs only, so the values are
// the same at any thread count and bit for bit the torch path's (tests/test_native_solids.py),
// but for a NaN made from NaN or infinite velocities, which may come out with another sign or
// payload (torch subtracts as a + (-1) b; the integrator stops the run at such a step anyway).
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <cmath>
#include <cstdint>
#include <limits>
#include <tuple>

namespace {

using torch::Tensor;

void check(const Tensor& t, const Tensor& like, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == like.scalar_type(), name,
              ": a CPU tensor of the positions' dtype");
}

void check_points(const Tensor& x, const char* name) {
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3, name, ": (N, 3)");
}

// torch.clamp_min(v, 0) / clamp_max(v, 0): the input where it is not beyond 0 (a -0 and a
// NaN are kept)
template <typename T> inline T clamp_min0(T v) { return v < T(0) ? T(0) : v; }
template <typename T> inline T clamp_max0(T v) { return v > T(0) ? T(0) : v; }
// torch.minimum / maximum: NaN if either is
template <typename T> inline T nan_min(T a, T b) {
  return (std::isnan(a) || std::isnan(b)) ? std::numeric_limits<T>::quiet_NaN() : (a < b ? a : b);
}
template <typename T> inline T nan_max(T a, T b) {
  return (std::isnan(a) || std::isnan(b)) ? std::numeric_limits<T>::quiet_NaN() : (a > b ? a : b);
}

// clamp_to_box: every axis where x < lo (x > hi) takes lo (hi), and its velocity component
// loses the part out of the box (clamp_min / clamp_max at 0). (x_old is not needed.)
template <typename T>
void clamp_one(const T*, const T* x1, const T* vv, const T* lo, const T* hi, T* xo, T* vo) {
  for (int a = 0; a < 3; ++a) {
    const bool below = x1[a] < lo[a], above = x1[a] > hi[a];
    xo[a] = below ? lo[a] : (above ? hi[a] : x1[a]);
    vo[a] = below ? clamp_min0(vv[a]) : (above ? clamp_max0(vv[a]) : vv[a]);
  }
}

// BoxSolid.collide with its box [lo, hi] already grown by the margin: a particle whose
// straight path x_old -> x enters the box stops where it enters, on that face, and loses its
// velocity component into the face; one inside at x_old and still inside at x leaves by the
// nearest face (BoxSolid.closest) with its velocity into that face removed; any other
// particle is left as it is.
template <typename T>
void collide_one(const T* x0, const T* x1, const T* vv, const T* lo, const T* hi, T* xo,
                 T* vo) {
  T d[3];
  bool inside_new = true, crosses = true, inside_old = true, in_slab = true;
  for (int a = 0; a < 3; ++a) {
    d[a] = x1[a] - x0[a];
    inside_new = inside_new && (x1[a] > lo[a] && x1[a] < hi[a]);
    const T mn = nan_min(x0[a], x1[a]), mx = nan_max(x0[a], x1[a]);
    crosses = crosses && (mn < hi[a] && mx > lo[a]);
    const bool in_old = x0[a] > lo[a] && x0[a] < hi[a];
    inside_old = inside_old && in_old;
    in_slab = in_slab && (in_old || d[a] != T(0));
  }
  for (int a = 0; a < 3; ++a) {
    xo[a] = x1[a];
    vo[a] = vv[a];
  }
  if (!(inside_new || crosses)) return;
  const T inf = std::numeric_limits<T>::infinity();
  T t_near[3], t_far[3];
  for (int a = 0; a < 3; ++a) {
    const T safe = d[a] == T(0) ? T(1) : d[a];
    const T t_lo = (lo[a] - x0[a]) / safe, t_hi = (hi[a] - x0[a]) / safe;
    t_near[a] = d[a] == T(0) ? -inf : nan_min(t_lo, t_hi);
    t_far[a] = d[a] == T(0) ? inf : nan_max(t_lo, t_hi);
  }
  // torch.max(-1): the largest, the first of equals, a NaN first of all
  int axis = 0;
  T t_enter = t_near[0];
  for (int a = 1; a < 3 && !std::isnan(t_enter); ++a)
    if (std::isnan(t_near[a]) || t_near[a] > t_enter) {
      t_enter = t_near[a];
      axis = a;
    }
  T t_exit = t_far[0];
  for (int a = 1; a < 3; ++a) t_exit = nan_min(t_exit, t_far[a]);
  const bool entered = !inside_old && in_slab && t_enter < t_exit && t_enter >= T(0) &&
                       t_enter <= T(1);
  if (entered) {
    const bool from_below = d[axis] > T(0);
    for (int a = 0; a < 3; ++a) xo[a] = x0[a] + t_enter * d[a];
    xo[axis] = from_below ? lo[axis] : hi[axis];
    vo[axis] = from_below ? clamp_max0(vv[axis]) : clamp_min0(vv[axis]);
    return;
  }
  if (!(inside_old && inside_new)) return;
  // BoxSolid.closest: the nearest face by torch.argmin over (x - lo, hi - x), the first of
  // equals (a NaN first of all); its point and outward normal n, then v - min(v . n, 0) n
  T depth[6];
  for (int a = 0; a < 3; ++a) {
    depth[a] = x1[a] - lo[a];
    depth[3 + a] = hi[a] - x1[a];
  }
  int face = 0;
  for (int f = 1; f < 6 && !std::isnan(depth[face]); ++f)
    if (std::isnan(depth[f]) || depth[f] < depth[face]) face = f;
  const int ax = face % 3;
  const bool upper = face >= 3;
  T n[3] = {T(0), T(0), T(0)};
  n[ax] = upper ? T(1) : T(-1);
  xo[ax] = upper ? hi[ax] : lo[ax];
  T vn = T(0);
  for (int a = 0; a < 3; ++a) vn += vv[a] * n[a];
  const T c = clamp_max0(vn);
  for (int a = 0; a < 3; ++a) vo[a] = vv[a] - c * n[a];
}

// (x, v) after a solid's collision ``One`` for every particle (x_old, x, v: (N, 3); lo, hi:
// (3) the box's corners; all of one floating dtype on the CPU), the particles split over
// torch's threads: each result depends on its own particle only.
template <template <typename> class One>
std::tuple<Tensor, Tensor> per_particle(Tensor x_old, Tensor x, Tensor v, Tensor lo, Tensor hi) {
  check_points(x, "x");
  TORCH_CHECK(x_old.sizes() == x.sizes() && v.sizes() == x.sizes(),
              "x_old, v: the shape of x");
  TORCH_CHECK(x.is_floating_point(), "x: float32 or float64");
  for (const Tensor* t : {&x_old, &x, &v, &lo, &hi}) check(*t, x, "x_old, x, v, lo, hi");
  TORCH_CHECK(lo.numel() == 3 && hi.numel() == 3, "lo, hi: three values");
  x_old = x_old.contiguous();
  x = x.contiguous();
  v = v.contiguous();
  lo = lo.contiguous();
  hi = hi.contiguous();
  Tensor xo = torch::empty_like(x), vo = torch::empty_like(v);
  const int64_t n = x.size(0);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "box collision", [&] {
    const scalar_t* X0 = x_old.data_ptr<scalar_t>();
    const scalar_t* X1 = x.data_ptr<scalar_t>();
    const scalar_t* V = v.data_ptr<scalar_t>();
    const scalar_t* L = lo.data_ptr<scalar_t>();
    const scalar_t* H = hi.data_ptr<scalar_t>();
    scalar_t* XO = xo.data_ptr<scalar_t>();
    scalar_t* VO = vo.data_ptr<scalar_t>();
    at::parallel_for(0, n, 4096, [&](int64_t b, int64_t e) {
      for (int64_t p = b; p < e; ++p)
        One<scalar_t>::apply(X0 + 3 * p, X1 + 3 * p, V + 3 * p, L, H, XO + 3 * p, VO + 3 * p);
    });
  });
  return {xo, vo};
}

template <typename T> struct Clamp {
  static void apply(const T* x0, const T* x1, const T* v, const T* lo, const T* hi, T* xo,
                    T* vo) { clamp_one(x0, x1, v, lo, hi, xo, vo); }
};
template <typename T> struct Collide {
  static void apply(const T* x0, const T* x1, const T* v, const T* lo, const T* hi, T* xo,
                    T* vo) { collide_one(x0, x1, v, lo, hi, xo, vo); }
};

std::tuple<Tensor, Tensor> clamp_to_box(Tensor x, Tensor v, Tensor lo, Tensor hi) {
  return per_particle<Clamp>(x, x, v, lo, hi);
}

std::tuple<Tensor, Tensor> box_solid_collide(Tensor x_old, Tensor x, Tensor v, Tensor lo,
                                             Tensor hi) {
  return per_particle<Collide>(x_old, x, v, lo, hi);
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("clamp_to_box", &clamp_to_box);
  m.def("box_solid_collide", &box_solid_collide);
}
