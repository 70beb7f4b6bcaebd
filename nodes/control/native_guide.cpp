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
//
// The kernels live in headers named for what they hold, all compiled here as one translation
// unit (nodes/native_build.py digests them with this file): guide_solve.h (the CG solve),
// guide_fields.h (deposit, smoothing, sampling, region weights), guide_terms.h (the per-cell
// passes before and after the solve), guide_frames.h (the /guide record's frames);
// guide_common.h what they share.
#include "guide_common.h"
#include "guide_solve.h"
#include "guide_fields.h"
#include "guide_terms.h"
#include "guide_frames.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("screened_poisson", &screened_poisson);
  m.def("deposit", &deposit);
  m.def("deposit_reach", &deposit_reach);
  m.def("smooth", &smooth);
  m.def("sample", &sample);
  m.def("sample_apply", &sample_apply);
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
