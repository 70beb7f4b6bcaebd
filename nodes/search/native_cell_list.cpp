// Native (C++ / OpenMP) cell list for exact fixed-radius neighbour search.
//
// Built at first use by nodes/search/native.py (torch.utils.cpp_extension.load); see the
// docstring there for the contract. In short: every pair (i, j) with
// ((q_i - s_j) ** 2).sum(-1) < r ** 2, computed in the input dtype exactly as the brute force
// does ((dx*dx + dy*dy) + dz*dz, no fused multiply-add: built with -ffp-contract=off), sorted by
// i then j, int64; a self search leaves out i == j.
//
// Layout. The axis with the largest extent of the sources is the major axis. Cells are r'/K
// wide along the two minor axes (a row of cells along the major axis is a column) and r'/D long
// along the major axis (r' is r padded by more than any rounding, see padded_radius). Sources
// are counting-sorted by the linear cell key (z * ny + y) * nx + x, so a column is one
// contiguous run of the sorted array, its cells in order, and a start table gives each cell's
// first sorted position. When that table would exceed 4 M + 2^20 cells (sparse scenes, huge
// coordinate ranges) D is halved, and below D = 1 the table is replaced by the sorted list of
// occupied cells, looked up by binary search (same pairs, slower).
//
// Scan. A query visits the (2K + 1)^2 columns around its own (K = 1: 9 columns r' wide); a
// column whose minor-plane gap g to the query is at least r' is skipped, in the others only the
// cells within sqrt(r'^2 - g^2) of the query along the major axis, one contiguous range of the
// sorted array (the half-widths come from a small table over g in steps of 1/Q column, rounded
// towards more cells). Every bound is conservative (cells only prune) and the exact test
// decides, LANES candidates at a time with the tail masked (no data-dependent branch per
// candidate). Queries are taken in cell order (locality), in blocks of BLOCK: a cross search
// leaves out the queries no source can reach (the sources' occupied cells dilated by a scan's
// reach, Sources::reachable) and takes the rest by a counting sort of their cells when they
// are many, else, against few sources (mostly in the cache whatever the order), in index
// order. Each block collects its hits (original source indices) query by query and sorts each
// query's short list (by rank, branch-free), so a query's neighbours come out in increasing j.
// Blocks are fixed, so the result does not depend on the threads. Then one parallel pass writes
// the int64 output at each query's offset (prefix sum of the counts), on transparent huge pages
// where the OS offers them, with the pairs' geometry when asked; the offsets are returned too.
//
// A cross search skips queries farther than r' (plus two cells) from the sources' bounding box
// along some axis: any position, however far or large, is safe. Its sources' side (grid, sorted
// sources, cell table) is kept for the source tensors seen last (KeptSources: a boundary's
// static wall samples are searched against every step's fluid), so it sorts only its queries. Memory is linear in N, M and
// the number of pairs (the hits are held once as index_t, once in the int64 output).
#include <torch/extension.h>

#include <omp.h>

#if defined(__linux__)
#include <stdlib.h>
#include <sys/mman.h>
#endif

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <exception>
#include <limits>
#include <memory>
#include <tuple>
#include <vector>

namespace {

constexpr int K = 1;               // columns r'/K wide: a query scans (2K + 1)^2 columns
constexpr int64_t BLOCK = 256;     // queries per unit of parallel work
constexpr int LANES = 8;           // candidates tested at once (a fixed-length, vectorised loop)

// LANES values of scalar_t as one vector (GCC / Clang vector extensions: the arithmetic is lane
// by lane, IEEE like the scalar code, and -ffp-contract=off keeps it free of fused
// multiply-adds); x - Vec{} broadcasts a scalar x
template <typename scalar_t>
using Vec __attribute__((vector_size(LANES * sizeof(scalar_t)))) = scalar_t;
constexpr size_t RANK_SORT_MAX = 64;  // longer lists of hits: std::sort
constexpr double SLACK = 1.0 / 64; // cells added to each end of a major-axis range
constexpr int Q = 32;              // gaps to a column are tabulated in steps of 1/Q column
constexpr double FLOOR_OFF = 64.0; // > reach + 2 + w: makes the floor a truncation
// a cross search against at most this many sources (their sorted arrays at most 1-2 MiB,
// mostly in the cache whatever the order) takes queries too few for the counting sort in index
// order: sorting them by cell cost more than their locality gained (measured: a boundary's
// 31 592 wall samples against 20 026 fluid queries, 0.96 -> 0.67 ms)
constexpr int64_t CACHED_SOURCES = 1 << 16;

// Radius deciding which cells to scan: above r by more than any rounding can move a pair (a
// pair accepted by the float test is at most a few eps of the dtype beyond r; float64 cell
// coordinates are off by a few eps64 * |x|). The same formula as the pure-torch cell list.
double padded_radius(double r, double eps, double max_abs) {
  return r * (1.0 + 64.0 * eps) + 64.0 * std::ldexp(1.0, -52) * (max_abs + r);
}

// The grid: cell sizes, origins and counts per original axis (0, 1, 2).
struct Grid {
  int mj = 0, ay = 1, az = 2;       // major axis, the two minor axes
  double size[3] = {1, 1, 1};       // cell size per axis
  double origin[3] = {0, 0, 0};     // floor(lo / size): cell coordinates start at 0
  int64_t n[3] = {1, 1, 1};         // cells per axis
  double reach[3] = {K, K, K};      // r' in cells per axis (K minor, D major)
  bool dense = true;

  double coord(double x, int a) const { return x / size[a] - origin[a]; }
  int64_t cell(double x, int a) const {     // clamped: conservative, and safe for rounding
    double u = std::floor(coord(x, a));
    return static_cast<int64_t>(std::min(std::max(u, 0.0), static_cast<double>(n[a] - 1)));
  }
};

using Key3 = std::array<int64_t, 3>;         // (z, y, x) cell of the sparse layout

template <typename index_t>
struct Table {
  // dense: start[(z * ny + y) * nx + x] is the first sorted position of a cell, size cells + 1;
  // sparse: the sorted occupied cells and their first sorted positions (size cells + 1)
  std::vector<index_t> start;
  std::vector<Key3> cells;

  // sorted positions [first, last) of cells x0..x1 of column (y, z)
  void range(const Grid& g, int64_t y, int64_t z, int64_t x0, int64_t x1, index_t& first,
             index_t& last) const {
    if (g.dense) {
      int64_t base = (z * g.n[g.ay] + y) * g.n[g.mj];
      first = start[base + x0];
      last = start[base + x1 + 1];
      return;
    }
    auto lo = std::lower_bound(cells.begin(), cells.end(), Key3{z, y, x0});
    auto hi = std::lower_bound(lo, cells.end(), Key3{z, y, x1 + 1});
    first = start[lo - cells.begin()];
    last = start[hi - cells.begin()];
  }
};

template <typename scalar_t>
int64_t count_nonfinite(const scalar_t* x, int64_t n) {
  int64_t bad = 0;
#pragma omp parallel for reduction(+ : bad) schedule(static)
  for (int64_t k = 0; k < n; ++k) {
    bad += !(std::isfinite(x[3 * k]) && std::isfinite(x[3 * k + 1]) && std::isfinite(x[3 * k + 2]));
  }
  return bad;
}

// Sort the n distinct values of a[] ascending. Short lists (a query's ~30 hits) by rank: each
// value goes to the number of values below it, a branch-free, vectorised O(n^2) count that
// beats std::sort's mispredicted branches at these lengths.
template <typename index_t>
void sort_small(index_t* a, size_t n) {
  if (n > RANK_SORT_MAX) {
    std::sort(a, a + n);
    return;
  }
  // padded to a multiple of 8 with the largest value, which is below no value: a fixed-stride
  // loop without a scalar tail
  index_t buf[RANK_SORT_MAX];
  const size_t n8 = (n + 7) & ~size_t(7);
  for (size_t k = 0; k < n; ++k) buf[k] = a[k];
  for (size_t k = n; k < n8; ++k) buf[k] = std::numeric_limits<index_t>::max();
  for (size_t k = 0; k < n; ++k) {
    const index_t v = buf[k];
    index_t rank = 0;
    for (size_t m = 0; m < n8; ++m) rank += buf[m] < v;
    a[rank] = v;
  }
}

// An uninitialised int64 tensor of n elements. Large ones are put on transparent huge pages
// where the OS offers them (Linux, THP "madvise" or "always"): the output is written once, and
// first touches of 4 KiB pages (a fault each) cost as much as the writes themselves.
at::Tensor empty_int64(int64_t n) {
  const auto opts = at::TensorOptions().dtype(at::kLong);
#if defined(__linux__)
  constexpr size_t HUGE_PAGE = size_t(2) << 20;
  const size_t bytes = static_cast<size_t>(n) * sizeof(int64_t);
  if (bytes >= 2 * HUGE_PAGE) {
    const size_t alloc = (bytes + HUGE_PAGE - 1) / HUGE_PAGE * HUGE_PAGE;
    void* ptr = nullptr;
    if (posix_memalign(&ptr, HUGE_PAGE, alloc) == 0) {
      madvise(ptr, alloc, MADV_HUGEPAGE);   // a hint: without it, ordinary pages
      return at::from_blob(ptr, {n}, [](void* p) { free(p); }, opts);
    }
  }
#endif
  return at::empty({n}, opts);
}

// Run body(b) for every block b in parallel, one block at a time to whichever thread is free
// (a preview's search has 6-30 blocks of unequal cost: handed out four at a time, one thread
// took up to two thirds of them; one at a time made the obstacle preview's self search 11 %
// and its wall search 14 % faster, docs/benchmarks.md); rethrow the first exception.
template <typename F>
void parallel_blocks(int64_t nblocks, const F& body) {
  std::exception_ptr error;
  std::atomic<bool> failed{false};   // read by every thread, set under the critical section
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t b = 0; b < nblocks; ++b) {
    if (failed.load(std::memory_order_relaxed)) continue;
    try {
      body(b);
    } catch (...) {
#pragma omp critical
      {
        if (!failed.load(std::memory_order_relaxed)) error = std::current_exception();
        failed.store(true, std::memory_order_relaxed);
      }
    }
  }
  if (error) std::rethrow_exception(error);
}

// The sources' side of a search: the grid, the sources sorted by cell (their coordinates one
// array per axis, padded by LANES zeros for the masked tail of a range, and the source index of
// each) and the cell table.
template <typename scalar_t, typename index_t>
struct Sources {
  Grid g;
  Table<index_t> table;
  std::vector<index_t> order;             // sorted position -> source index
  std::vector<scalar_t> sx, sy, sz;
  std::vector<index_t> sj;
  // cross searches, dense grids, queries many against the cells: reachable[c] is 0 only when
  // no source lies within K columns of cell c across and D + 1 cells along the major axis (a
  // box holding every cell a query in c scans), so such a query is skipped without scanning;
  // empty: no pruning. Built with the sources' side, so a kept side (the walls) builds it once
  std::vector<uint8_t> reachable;

  // ``queries``: how many points the first search takes (0: a self search, no mask)
  Sources(const scalar_t* s, int64_t ns, double r, int64_t queries) {
    // bounds of the sources (float64)
    double lo[3], hi[3];
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::numeric_limits<double>::infinity();
      hi[a] = -lo[a];
    }
    for (int64_t k = 0; k < ns; ++k) {
      for (int a = 0; a < 3; ++a) {
        double v = static_cast<double>(s[3 * k + a]);
        lo[a] = std::min(lo[a], v);
        hi[a] = std::max(hi[a], v);
      }
    }
    double max_abs = 0.0;
    for (int a = 0; a < 3; ++a) max_abs = std::max({max_abs, std::fabs(lo[a]), std::fabs(hi[a])});
    const double rp = padded_radius(r, std::numeric_limits<scalar_t>::epsilon(), max_abs);

    double ext[3] = {hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]};
    g.mj = static_cast<int>(std::max_element(ext, ext + 3) - ext);
    g.ay = (g.mj + 1) % 3;
    g.az = (g.mj + 2) % 3;
    auto set_axis = [&](int a, double size, double reach) {
      g.size[a] = size;
      g.reach[a] = reach;
      g.origin[a] = std::floor(lo[a] / size);
      g.n[a] = static_cast<int64_t>(std::floor(hi[a] / size) - g.origin[a]) + 1;
    };
    set_axis(g.ay, rp / K, K);
    set_axis(g.az, rp / K, K);
    const double budget = 4.0 * static_cast<double>(ns) + 1048576.0;
    g.dense = false;
    for (int D = 8; D >= 1; D /= 2) {
      set_axis(g.mj, rp / D, D);
      if (static_cast<double>(g.n[0]) * g.n[1] * g.n[2] <= budget) {
        g.dense = true;
        break;
      }
    }
    if (!g.dense) set_axis(g.mj, rp / K, K);

    // sort the sources by cell
    order.resize(ns);
    const int64_t nx = g.n[g.mj], ny = g.n[g.ay];
    if (g.dense) {
      const int64_t ncells = g.n[0] * g.n[1] * g.n[2];
      std::vector<int64_t> key(ns);
  #pragma omp parallel for schedule(static)
      for (int64_t k = 0; k < ns; ++k) {
        const scalar_t* p = s + 3 * k;
        key[k] = (g.cell(p[g.az], g.az) * ny + g.cell(p[g.ay], g.ay)) * nx + g.cell(p[g.mj], g.mj);
      }
      table.start.assign(ncells + 1, 0);
      for (int64_t k = 0; k < ns; ++k) ++table.start[key[k] + 1];
      for (int64_t c = 0; c < ncells; ++c) table.start[c + 1] += table.start[c];
      std::vector<index_t> next(table.start.begin(), table.start.end() - 1);
      for (int64_t k = 0; k < ns; ++k) order[next[key[k]]++] = static_cast<index_t>(k);
    } else {
      std::vector<Key3> key(ns);
  #pragma omp parallel for schedule(static)
      for (int64_t k = 0; k < ns; ++k) {
        const scalar_t* p = s + 3 * k;
        key[k] = Key3{g.cell(p[g.az], g.az), g.cell(p[g.ay], g.ay), g.cell(p[g.mj], g.mj)};
      }
      for (int64_t k = 0; k < ns; ++k) order[k] = static_cast<index_t>(k);
      std::sort(order.begin(), order.end(), [&](index_t a, index_t b) {
        return key[a] < key[b] || (key[a] == key[b] && a < b);
      });
      for (int64_t k = 0; k < ns; ++k) {
        const Key3& c = key[order[k]];
        if (table.cells.empty() || table.cells.back() != c) {
          table.cells.push_back(c);
          table.start.push_back(static_cast<index_t>(k));
        }
      }
      table.start.push_back(static_cast<index_t>(ns));
    }
    // the mask costs a few passes over the cells: worth it where the queries are many
    // against them (the counting sort's test); few queries are cheaper scanned
    if (queries > 0 && g.dense && 16 * queries >= g.n[0] * g.n[1] * g.n[2]) build_reachable();
    // sorted source coordinates, one array per axis
    // (padded by LANES zeros for the masked tail of a range), and the source index of each
    sx.assign(ns + LANES, 0);
    sy.assign(ns + LANES, 0);
    sz.assign(ns + LANES, 0);
    sj.assign(ns + LANES, 0);
  #pragma omp parallel for schedule(static)
    for (int64_t k = 0; k < ns; ++k) {
      const scalar_t* p = s + 3 * static_cast<int64_t>(order[k]);
      sx[k] = p[0];
      sy[k] = p[1];
      sz[k] = p[2];
      sj[k] = order[k];
    }
  }

  // reachable: the occupied cells dilated by the reach of a query's scan, one axis at a time
  // (a running count over a window along each row), so it costs a few passes over the cells
  void build_reachable() {
    const int64_t nx = g.n[g.mj], ny = g.n[g.ay], nz = g.n[g.az];
    const int64_t ncells = nx * ny * nz;
    std::vector<uint8_t> a(ncells), b(ncells);
    for (int64_t c = 0; c < ncells; ++c) a[c] = table.start[c + 1] > table.start[c];
    // along the major axis: +-(D + 1) cells (a query's range is within floor(ux) +- (D + 1);
    // a pair within r' is at most D cells away, so one cell of margin)
    const int64_t wx = static_cast<int64_t>(g.reach[g.mj]) + 1;
    auto dilate = [](const uint8_t* in, uint8_t* out, int64_t n, int64_t stride, int64_t w) {
      int64_t count = 0;                  // occupied cells in [k - w, k + w]
      for (int64_t k = 0; k < std::min(n, w); ++k) count += in[k * stride];
      for (int64_t k = 0; k < n; ++k) {
        if (k + w < n) count += in[(k + w) * stride];
        if (k - w - 1 >= 0) count -= in[(k - w - 1) * stride];
        out[k * stride] = count > 0;
      }
    };
    for (int64_t zy = 0; zy < nz * ny; ++zy) dilate(&a[zy * nx], &b[zy * nx], nx, 1, wx);
    for (int64_t z = 0; z < nz; ++z)              // across: +-K columns along y, then z
      for (int64_t x = 0; x < nx; ++x) dilate(&b[z * ny * nx + x], &a[z * ny * nx + x], ny, nx, K);
    for (int64_t yx = 0; yx < ny * nx; ++yx) dilate(&a[yx], &b[yx], nz, ny * nx, K);
    reachable = std::move(b);
  }

  // false only when a query at cell coordinates u (g.coord per original axis) certainly finds
  // no source (reachable says so for its cell); a query outside the grid is scanned as before
  bool may_reach(const double* u) const {
    if (reachable.empty()) return true;
    int64_t c[3];
    const int axes[3] = {g.az, g.ay, g.mj};
    for (int k = 0; k < 3; ++k) {
      const double f = std::floor(u[axes[k]]);
      if (!(f >= 0.0 && f < static_cast<double>(g.n[axes[k]]))) return true;
      c[k] = static_cast<int64_t>(f);
    }
    return reachable[(c[0] * g.n[g.ay] + c[1]) * g.n[g.mj] + c[2]] != 0;
  }
};

// The sources of the last cross searches (a boundary's static wall samples, searched against
// every step's fluid): their side of the search is kept while the tensor lives (a weak
// reference: its memory cannot be freed and another take its place unnoticed) and until it is
// written (its version counter), for the same radius, so that such a search sorts only its
// queries. Inference tensors, which have no version counter, are not kept, and writes the
// counter does not see (through .numpy(), .data or another alias of the memory) are not seen
// either: a source tensor is not written behind torch's back between searches (the walls are
// never written once sampled). An entry whose tensor has died is dropped at the next search.
// Called with the GIL held (pybind11's default), so the list needs no lock.
template <typename scalar_t, typename index_t>
struct KeptSources {
  c10::weak_intrusive_ptr<c10::TensorImpl> tensor;
  const void* data; int64_t numel; int64_t version; double r;
  std::shared_ptr<const Sources<scalar_t, index_t>> sources;
};
constexpr size_t KEPT_SOURCES = 4;

template <typename scalar_t, typename index_t>
std::vector<KeptSources<scalar_t, index_t>>& kept_list() {
  static std::vector<KeptSources<scalar_t, index_t>> kept;
  return kept;
}

template <typename scalar_t, typename index_t>
std::shared_ptr<const Sources<scalar_t, index_t>> kept_sources(const at::Tensor& t, double r) {
  if (t.is_inference()) return nullptr;
  const auto& kept = kept_list<scalar_t, index_t>();
  const int64_t version = t._version();
  for (const auto& k : kept) {
    if (k.data == t.data_ptr() && k.numel == t.numel() && k.version == version && k.r == r) {
      auto alive = k.tensor.lock();
      if (alive && alive.get() == t.unsafeGetTensorImpl()) return k.sources;
    }
  }
  return nullptr;
}

template <typename scalar_t, typename index_t>
void keep_sources(const at::Tensor& t, double r,
                  std::shared_ptr<const Sources<scalar_t, index_t>> sources) {
  if (t.is_inference()) return;
  auto& kept = kept_list<scalar_t, index_t>();
  kept.erase(std::remove_if(kept.begin(), kept.end(), [](const auto& k) {
               return k.tensor.expired();
             }), kept.end());
  if (kept.size() >= KEPT_SOURCES) kept.erase(kept.begin());
  kept.push_back({c10::weak_intrusive_ptr<c10::TensorImpl>(t.getIntrusivePtr()), t.data_ptr(),
                  t.numel(), t._version(), r, std::move(sources)});
}

// What a search returns: the pairs (i, j), a status (0 ok, 1 non-finite query, 2 non-finite
// source), the run offsets of i (nq + 1: query k's pairs are offsets[k] .. offsets[k + 1] - 1),
// and with geometry the pair geometry at these positions (else empty),
// dx = q[i] - s[j] as (3, P) rows and r = sqrt((dx*dx + dy*dy) + dz*dz), the arithmetic of
// nodes/native_pairs.cpp's geometry (both built without fused multiply-adds), bit for bit.
using SearchOut = std::tuple<at::Tensor, at::Tensor, int64_t, at::Tensor, at::Tensor, at::Tensor>;

template <typename scalar_t, typename index_t>
SearchOut search(const at::Tensor& query_t, const at::Tensor& source_t, bool self_search,
                 double r, bool geometry) {
  const scalar_t* q = query_t.data_ptr<scalar_t>();
  const scalar_t* s = self_search ? q : source_t.data_ptr<scalar_t>();
  const int64_t nq = query_t.size(0);
  const int64_t ns = self_search ? nq : source_t.size(0);
  auto opts = at::TensorOptions().dtype(at::kLong);
  auto empty = [&](int64_t status) {
    return std::make_tuple(at::empty({0}, opts), at::empty({0}, opts), status,
                           at::zeros({nq + 1}, opts),
                           at::empty({3, 0}, query_t.options()),
                           at::empty({0}, query_t.options()));
  };
  // finiteness first (status 1: query, 2: source), as the other backends validate before
  // looking at sizes
  if (count_nonfinite(q, nq)) return empty(1);
  std::shared_ptr<const Sources<scalar_t, index_t>> src =
      self_search ? nullptr : kept_sources<scalar_t, index_t>(source_t, r);
  if (!src && !self_search && count_nonfinite(s, ns)) return empty(2);
  if (nq == 0 || ns == 0) return empty(0);
  if (!src) {
    src = std::make_shared<const Sources<scalar_t, index_t>>(s, ns, r, self_search ? 0 : nq);
    if (!self_search) keep_sources<scalar_t, index_t>(source_t, r, src);
  }
  const Grid& g = src->g;
  const Table<index_t>& table = src->table;
  const std::vector<index_t>& order = src->order;
  const std::vector<scalar_t>& sx = src->sx;
  const std::vector<scalar_t>& sy = src->sy;
  const std::vector<scalar_t>& sz = src->sz;
  const std::vector<index_t>& sj = src->sj;
  const int64_t nx = g.n[g.mj], ny = g.n[g.ay];

  // the queries in cell order (a self search: the sorted sources); a cross search leaves out
  // queries out of reach of the bounding box and those the reachable mask rules out, and
  // takes the rest by a counting sort of their cells when they are many, sorted by cell
  // against many sources, else in index order
  std::vector<index_t> qorder;
  if (self_search) {
    qorder = order;
  } else {
    // which queries to scan: a flag each, in parallel (each query's own), then compacted in
    // index order
    std::vector<uint8_t> scan(nq);
  #pragma omp parallel for schedule(static)
    for (int64_t k = 0; k < nq; ++k) {
      double u[3];
      bool near = true;
      for (int a = 0; a < 3; ++a) {
        u[a] = g.coord(static_cast<double>(q[3 * k + a]), a);
        near = near && u[a] >= -(g.reach[a] + 2.0) &&
               u[a] <= static_cast<double>(g.n[a]) + g.reach[a] + 2.0;
      }
      scan[k] = near && src->may_reach(u);
    }
    std::vector<index_t> kept;
    kept.reserve(nq);
    for (int64_t k = 0; k < nq; ++k) {
      if (scan[k]) kept.push_back(static_cast<index_t>(k));
    }
    auto qkey = [&](index_t k) {
      const scalar_t* p = q + 3 * static_cast<int64_t>(k);
      return (g.cell(p[g.az], g.az) * ny + g.cell(p[g.ay], g.ay)) * nx + g.cell(p[g.mj], g.mj);
    };
    const int64_t nk = static_cast<int64_t>(kept.size());
    if (g.dense && 16 * nk >= static_cast<int64_t>(table.start.size())) {   // counting sort
      std::vector<index_t> next(table.start.size(), 0);
      std::vector<int64_t> key(nk);
      for (int64_t k = 0; k < nk; ++k) {
        key[k] = qkey(kept[k]);
        ++next[key[k] + 1];
      }
      for (size_t c = 1; c < next.size(); ++c) next[c] += next[c - 1];
      qorder.resize(nk);
      for (int64_t k = 0; k < nk; ++k) qorder[next[key[k]]++] = kept[k];
    } else if (g.dense && ns > CACHED_SOURCES) {   // few queries, many sources: sort them
      std::vector<std::pair<int64_t, index_t>> kk(nk);
      for (int64_t k = 0; k < nk; ++k) kk[k] = {qkey(kept[k]), kept[k]};
      std::sort(kk.begin(), kk.end());
      qorder.resize(nk);
      for (int64_t k = 0; k < nk; ++k) qorder[k] = kk[k].second;
    } else {
      qorder = std::move(kept);
    }
  }

  // scan: per block, the hits (original source indices) and the count of each query
  const int64_t nrun = static_cast<int64_t>(qorder.size());
  const int64_t nblocks = (nrun + BLOCK - 1) / BLOCK;
  std::vector<std::vector<index_t>> hits(nblocks);
  // one growing scratch buffer per thread; a finished block keeps an exact-size copy
  std::vector<std::vector<index_t>> scratch(std::max(1, omp_get_max_threads()));
  std::vector<index_t> counts(nrun);
  const scalar_t r2 = static_cast<scalar_t>(r * r);   // as torch compares a tensor with a scalar
  const Vec<scalar_t> vr2 = r2 - Vec<scalar_t>{};
  const int mj = g.mj, ay = g.ay, az = g.az;
  // half-widths (major-axis cells) of the range to scan in a column at gap (a, b) (minor
  // axes, in 1/Q columns, rounded down: conservative), -1 out of reach; no sqrt per column
  constexpr int GB = K * Q + 1;
  std::vector<double> width(GB * GB);
  for (int a = 0; a < GB; ++a) {
    for (int c = 0; c < GB; ++c) {
      const double g2 = (double(a) * a + double(c) * c) / (double(Q) * Q);
      width[a * GB + c] = g2 >= K * K ? -1.0 : g.reach[mj] / K * std::sqrt(K * K - g2) + SLACK;
    }
  }
  parallel_blocks(nblocks, [&](int64_t b) {
    std::vector<index_t>& out = scratch[std::min<size_t>(omp_get_thread_num(), scratch.size() - 1)];
    if (out.size() < size_t(BLOCK) * 64) out.resize(size_t(BLOCK) * 64);
    size_t used = 0;
    const int64_t p_end = std::min(nrun, (b + 1) * BLOCK);
    for (int64_t p = b * BLOCK; p < p_end; ++p) {
      const int64_t qi = qorder[p];
      const scalar_t* qp = q + 3 * qi;
      const scalar_t qx = qp[0], qy = qp[1], qz = qp[2];
      const Vec<scalar_t> vqx = qx - Vec<scalar_t>{}, vqy = qy - Vec<scalar_t>{},
                          vqz = qz - Vec<scalar_t>{};
      const index_t own = self_search ? static_cast<index_t>(p) : static_cast<index_t>(-1);
      const size_t first_hit = used;
      const double ux = g.coord(static_cast<double>(qp[mj]), mj);
      const double uy = g.coord(static_cast<double>(qp[ay]), ay);
      const double uz = g.coord(static_cast<double>(qp[az]), az);
      const double fy0 = std::floor(uy), fz0 = std::floor(uz);
      const int64_t iy = static_cast<int64_t>(fy0), iz = static_cast<int64_t>(fz0);
      const double fy = uy - fy0, fz = uz - fz0;
      int by[2 * K + 1], bz[2 * K + 1];   // gap to the column at offset d, in 1/Q columns
      for (int d = -K; d <= K; ++d) {
        by[d + K] = static_cast<int>(Q * (d > 0 ? d - fy : (d < 0 ? fy - d - 1 : 0.0)));
        bz[d + K] = static_cast<int>(Q * (d > 0 ? d - fz : (d < 0 ? fz - d - 1 : 0.0)));
      }
      for (int dz = -K; dz <= K; ++dz) {
        const int64_t cz = iz + dz;
        if (cz < 0 || cz >= g.n[az]) continue;
        const double* wrow = width.data() + std::min(bz[dz + K], GB - 1);
        for (int dy = -K; dy <= K; ++dy) {
          const int64_t cy = iy + dy;
          if (cy < 0 || cy >= g.n[ay]) continue;
          const double w = wrow[std::min(by[dy + K], GB - 1) * GB];
          if (w < 0) continue;
          // floor by truncation of a positive number (ux - w >= -(reach + 2) - w > -FLOOR_OFF)
          const int64_t xl = std::max<int64_t>(
              static_cast<int64_t>(ux - w + FLOOR_OFF) - static_cast<int64_t>(FLOOR_OFF), 0);
          const int64_t xh = std::min<int64_t>(
              static_cast<int64_t>(ux + w + FLOOR_OFF) - static_cast<int64_t>(FLOOR_OFF), nx - 1);
          if (xl > xh) continue;
          index_t s0, s1;
          table.range(g, cy, cz, xl, xh, s0, s1);
          // LANES candidates at a time, the tail masked (the arrays are padded by LANES):
          // no data-dependent branch for the ~3-12 candidates of a typical column
          for (index_t c0 = s0; c0 < s1; c0 += LANES) {
            if (used + LANES > out.size()) out.resize(2 * out.size());
            // the distance test on LANES candidates as vector operations (each lane the
            // scalar arithmetic, in the same order), then the tail and the query itself masked
            Vec<scalar_t> cx, cy, cz;
            std::memcpy(&cx, &sx[c0], sizeof cx);
            std::memcpy(&cy, &sy[c0], sizeof cy);
            std::memcpy(&cz, &sz[c0], sizeof cz);
            const Vec<scalar_t> dx = vqx - cx, dy_ = vqy - cy, dz_ = vqz - cz;
            const auto near = ((dx * dx + dy_ * dy_) + dz_ * dz_) < vr2;
            const index_t valid = s1 - c0;
            index_t* dst = out.data();
            for (int k = 0; k < LANES; ++k) {
              dst[used] = sj[c0 + k];
              used += (near[k] != 0) & (k < valid) & (c0 + k != own);
            }
          }
        }
      }
      sort_small(out.data() + first_hit, used - first_hit);
      counts[p] = static_cast<index_t>(used - first_hit);
    }
    hits[b].assign(out.begin(), out.begin() + used);
  });

  // offsets by query index, then the int64 output (and the geometry, in the same pass)
  at::Tensor out_offsets = at::zeros({nq + 1}, opts);
  int64_t* offset = out_offsets.data_ptr<int64_t>();
  for (int64_t p = 0; p < nrun; ++p) offset[static_cast<int64_t>(qorder[p]) + 1] = counts[p];
  for (int64_t k = 0; k < nq; ++k) offset[k + 1] += offset[k];
  const int64_t total = offset[nq];
  at::Tensor out_i = empty_int64(total), out_j = empty_int64(total);
  int64_t* oi = out_i.data_ptr<int64_t>();
  int64_t* oj = out_j.data_ptr<int64_t>();
  at::Tensor out_dx = at::empty({3, geometry ? total : 0}, query_t.options());
  at::Tensor out_r = at::empty({geometry ? total : 0}, query_t.options());
  scalar_t* d0 = out_dx.data_ptr<scalar_t>();
  scalar_t* d1 = d0 + (geometry ? total : 0);
  scalar_t* d2 = d1 + (geometry ? total : 0);
  scalar_t* rr = out_r.data_ptr<scalar_t>();
  parallel_blocks(nblocks, [&](int64_t b) {
    std::vector<index_t>& h = hits[b];
    size_t k = 0;
    const int64_t p_end = std::min(nrun, (b + 1) * BLOCK);
    for (int64_t p = b * BLOCK; p < p_end; ++p) {
      const int64_t i = qorder[p];
      int64_t at = offset[i];
      const scalar_t* u = q + 3 * i;
      const int64_t first = at;
      for (index_t c = 0; c < counts[p]; ++c, ++at, ++k) {
        oi[at] = i;
        oj[at] = h[k];
        if (geometry) {
          const scalar_t* w = s + 3 * static_cast<int64_t>(h[k]);
          d0[at] = u[0] - w[0]; d1[at] = u[1] - w[1]; d2[at] = u[2] - w[2];
        }
      }
      if (geometry)   // the distances over the query's run, contiguous: a vectorised sqrt
        for (int64_t a = first; a < at; ++a)
          rr[a] = std::sqrt(d0[a] * d0[a] + d1[a] * d1[a] + d2[a] * d2[a]);
    }
    std::vector<index_t>().swap(h);
  });
  return std::make_tuple(out_i, out_j, int64_t(0), out_offsets, out_dx, out_r);
}

}  // namespace

// Pairs of query (N, 3) against source (M, 3), or query against itself when self_search.
// Both contiguous float32 or float64 CPU tensors; r finite and > 0 (validated in Python).
// Returns (i, j, status, offsets, dx, r): status 0 ok, 1 non-finite query, 2 non-finite source
// (then empty); offsets (N + 1); dx (3, P) and r (P) when geometry, else empty (SearchOut).
SearchOut radius_rows(const at::Tensor& query, const at::Tensor& source, bool self_search,
                      double r, bool wide_index, bool geometry) {
  TORCH_CHECK(query.device().is_cpu() && query.is_contiguous() && query.dim() == 2 &&
                  query.size(1) == 3, "native cell list: query must be a contiguous CPU (n, 3) tensor");
  if (!self_search) {
    TORCH_CHECK(source.device().is_cpu() && source.is_contiguous() && source.dim() == 2 &&
                    source.size(1) == 3 && source.scalar_type() == query.scalar_type(),
                "native cell list: source must be a contiguous CPU (m, 3) tensor of query's dtype");
  }
  if (query.scalar_type() == at::kFloat) {
    return wide_index ? search<float, int64_t>(query, source, self_search, r, geometry)
                      : search<float, int32_t>(query, source, self_search, r, geometry);
  }
  TORCH_CHECK(query.scalar_type() == at::kDouble, "native cell list: float32 or float64 only");
  return wide_index ? search<double, int64_t>(query, source, self_search, r, geometry)
                    : search<double, int32_t>(query, source, self_search, r, geometry);
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("radius_rows", &radius_rows, "exact fixed-radius pairs with their row offsets and, "
        "optionally, their geometry: native cell list");
}
