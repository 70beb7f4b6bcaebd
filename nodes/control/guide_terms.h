// The correction's per-cell passes (guide_solve.guide_correction) over the blocks where each
// run's fluid is: before the solve its mobility and source (guide_sources), after it the
// velocity change (guide_velocity), row by row over plain arrays.
#pragma once

#include "guide_common.h"

namespace {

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
GUIDE_CLONES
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
GUIDE_CLONES
void gradient_across(const float* __restrict lo, const float* __restrict hi, float* __restrict g,
                     int64_t len, float span) {
  for (int64_t k = 0; k < len; ++k) g[k] = (hi[k] - lo[k]) / span;
}

// The velocity change over one row of hr's block (guide_velocity): g0, g1, g2 the gradient of
// psi (0 without the position term), clamped here to ``fmax``; l the preview's four fields at
// the row's cells (rows of ``lstride``), h the HR run's (rows of ``hstride``), w and s the
// region's W and S; out d (rows of ``hstride``: dv, then S) and gs = |g| S.
GUIDE_CLONES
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

}  // namespace
