// The /guide record's frames (guide_track.py, guide_grid.encode / decode): the Hermite
// interpolation between two frames, float16 packing (F16C where the CPU has it) and
// unpacking, base64 text, and a frame's block from its stored values.
#pragma once

#include "guide_common.h"

namespace {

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

// out[b .. e) = the float32 values of the float16 bits low[i] | high[i] << 8: by c10::Half's
// arithmetic, or on an x86 CPU with F16C by its conversion instruction, eight at a time: the
// same bits for all 65 536 patterns (c10::Half quiets a signalling NaN as the instruction
// does; numpy keeps it signalling)
void from_half_scalar(const unsigned char* low, const unsigned char* high, float* out,
                      int64_t b, int64_t e) {
  for (int64_t i = b; i < e; ++i)
    out[i] = static_cast<float>(
        at::Half(static_cast<uint16_t>(low[i] | (high[i] << 8)), at::Half::from_bits()));
}

#if defined(__x86_64__) && defined(__GNUC__)
__attribute__((target("avx,f16c"))) void from_half_f16c(const unsigned char* low,
                                                         const unsigned char* high, float* out,
                                                         int64_t b, int64_t e) {
  int64_t i = b;
  for (; i + 8 <= e; i += 8) {
    const __m128i l = _mm_loadl_epi64(reinterpret_cast<const __m128i*>(low + i));
    const __m128i h = _mm_loadl_epi64(reinterpret_cast<const __m128i*>(high + i));
    _mm256_storeu_ps(out + i, _mm256_cvtph_ps(_mm_unpacklo_epi8(l, h)));
  }
  from_half_scalar(low, high, out, i, e);
}
#endif

void from_half(const unsigned char* low, const unsigned char* high, float* out, int64_t b,
               int64_t e) {
#if defined(__x86_64__) && defined(__GNUC__)
  static const bool f16c = __builtin_cpu_supports("f16c") && __builtin_cpu_supports("avx");
  if (f16c) return from_half_f16c(low, high, out, b, e);
#endif
  from_half_scalar(low, high, out, b, e);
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
  at::parallel_for(0, count, 65536, [&](int64_t b, int64_t e) {
    from_half(u, u + count, block, b, e);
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
