// Per-tile rasterisation kernels, 16 pixels (one 4x4 block) per vector.
// Included three times by render_cpu.cpp, each time inside its own namespace and under a
// different `#pragma GCC target`, so the same source is compiled for AVX-512, AVX2+FMA and
// baseline x86-64; render_cpu.cpp picks one at run time (__builtin_cpu_supports).
// Only this file's own functions and compiler builtins are used here (no std templates),
// so nothing compiled for a wide ISA can leak into the generic path through the linker.
//
// Model: Kerbl et al. 2023 (3DGS) forward.cu renderCUDA / backward.cu renderCUDA;
// the backward walks each pixel's list back to front, recovering T_i = T_{i+1} / (1 - a_i)
// and the normalised suffix S_i = a_{i+1} c_{i+1} + (1 - a_{i+1}) S_{i+1} (backward.cu).

#define AI static inline __attribute__((always_inline))

AI vf vsplat(float x) { return vf{} + x; }
AI vi isplat(int x) { return vi{} + x; }
AI vf vmin(vf a, vf b) { return a < b ? a : b; }
AI vf vmax(vf a, vf b) { return a > b ? a : b; }
typedef float vf8 __attribute__((vector_size(32)));
typedef int vi8 __attribute__((vector_size(32)));
typedef float vf4 __attribute__((vector_size(16)));
typedef int vi4 __attribute__((vector_size(16)));
AI vf8 lo8(vf x) { return __builtin_shufflevector(x, x, 0, 1, 2, 3, 4, 5, 6, 7); }
AI vf8 hi8(vf x) { return __builtin_shufflevector(x, x, 8, 9, 10, 11, 12, 13, 14, 15); }
AI vi8 lo8(vi x) { return __builtin_shufflevector(x, x, 0, 1, 2, 3, 4, 5, 6, 7); }
AI vi8 hi8(vi x) { return __builtin_shufflevector(x, x, 8, 9, 10, 11, 12, 13, 14, 15); }
AI vf4 lo4(vf8 x) { return __builtin_shufflevector(x, x, 0, 1, 2, 3); }
AI vf4 hi4(vf8 x) { return __builtin_shufflevector(x, x, 4, 5, 6, 7); }
AI vi4 lo4(vi8 x) { return __builtin_shufflevector(x, x, 0, 1, 2, 3); }
AI vi4 hi4(vi8 x) { return __builtin_shufflevector(x, x, 4, 5, 6, 7); }
#if REEF_ISA == 512
AI unsigned lane_bits(vi m) { return _mm512_test_epi32_mask((__m512i)m, (__m512i)m); }
#elif REEF_ISA == 2
AI unsigned lane_bits(vi m) {
  return (unsigned)_mm256_movemask_ps((__m256)lo8(m)) |
         ((unsigned)_mm256_movemask_ps((__m256)hi8(m)) << 8);
}
#else
AI unsigned lane_bits(vi m) {
  unsigned r = 0;
  for (int l = 0; l < 16; ++l) r |= (m[l] != 0 ? 1u : 0u) << l;
  return r;
}
#endif
#if REEF_ISA == 512
AI bool any_lane(vi m) { return _mm512_test_epi32_mask((__m512i)m, (__m512i)m) != 0; }
AI float hsum(vf x) { return _mm512_reduce_add_ps((__m512)x); }
AI int hmax(vi x) { return _mm512_reduce_max_epi32((__m512i)x); }
#else
AI bool any_lane(vi m) {
  vi8 o8 = lo8(m) | hi8(m);
  vi4 o4 = lo4(o8) | hi4(o8);
  return _mm_movemask_ps((__m128)o4) != 0;
}
AI float hsum(vf x) {
  vf8 s8 = lo8(x) + hi8(x);
  vf4 s4 = lo4(s8) + hi4(s8);
  vf4 s2 = s4 + __builtin_shufflevector(s4, s4, 2, 3, 0, 1);
  return s2[0] + s2[1];
}
AI int hmax(vi x) {
  int s = x[0];
  for (int l = 1; l < 16; ++l) s = x[l] > s ? x[l] : s;
  return s;
}
#endif

// Lane sums of up to 16 vectors: result lane j = sum of vector j. Four levels of
// "add the two halves, pack two vectors' halves into one" (a transpose-reduce).
AI vf pack_add(vf a, vf b, int lvl) {
  // lvl 0: 8+8, 1: 4+4 per 8, 2: 2+2 per 4, 3: 1+1 per 2
  if (lvl == 0)
    return __builtin_shufflevector(a, b, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23) +
           __builtin_shufflevector(a, b, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31);
  if (lvl == 1)
    return __builtin_shufflevector(a, b, 0, 1, 2, 3, 8, 9, 10, 11, 16, 17, 18, 19, 24, 25, 26, 27) +
           __builtin_shufflevector(a, b, 4, 5, 6, 7, 12, 13, 14, 15, 20, 21, 22, 23, 28, 29, 30, 31);
  if (lvl == 2)
    return __builtin_shufflevector(a, b, 0, 1, 4, 5, 8, 9, 12, 13, 16, 17, 20, 21, 24, 25, 28, 29) +
           __builtin_shufflevector(a, b, 2, 3, 6, 7, 10, 11, 14, 15, 18, 19, 22, 23, 26, 27, 30, 31);
  return __builtin_shufflevector(a, b, 0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30) +
         __builtin_shufflevector(a, b, 1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
}
// After level 0 a vector holds [a(8) b(8)]; level 1 of (ab, cd) -> [a(4) b(4) c(4) d(4)]...
// Final lane order after 4 levels of inputs v0..v15 paired (v0,v1), (v2,v3)...: the lane
// for v_j comes out at position j when pairs are formed in this nested order.
AI vf reduce10(vf v0, vf v1, vf v2, vf v3, vf v4, vf v5, vf v6, vf v7, vf v8, vf v9) {
  const vf z = {};
  // level 0: pairs -> each holds 2 vectors x 8 partial sums
  vf a01 = pack_add(v0, v1, 0), a23 = pack_add(v2, v3, 0), a45 = pack_add(v4, v5, 0),
     a67 = pack_add(v6, v7, 0), a89 = pack_add(v8, v9, 0);
  // level 1: 4 vectors x 4 partials
  vf b0 = pack_add(a01, a23, 1), b1 = pack_add(a45, a67, 1), b2 = pack_add(a89, z, 1);
  // level 2: 8 vectors x 2 partials
  vf c0 = pack_add(b0, b1, 2), c1 = pack_add(b2, z, 2);
  // level 3: 16 vectors x 1
  return pack_add(c0, c1, 3);
}

// exp(x) for x <= 0: Cephes expf (range reduction x = n ln2 + r, degree-5 minimax
// polynomial on |r| <= ln2/2), ~1 ulp. Round-to-nearest of x log2(e) via the 1.5 * 2^23
// trick (the build must not use -ffast-math, which would fold it away).
AI vf vexp(vf x) {
  x = vmax(x, vsplat(-87.0f));
  const vf magic = vsplat(12582912.0f);
  vf t = x * vsplat(1.44269504088896341f) + magic;
  vf n = t - magic;
  vi ni = (vi)t - (vi)magic;
  vf r = x - n * vsplat(0.693359375f);
  r = r - n * vsplat(-2.12194440e-4f);
  vf p = vsplat(1.9875691500E-4f);
  p = p * r + vsplat(1.3981999507E-3f);
  p = p * r + vsplat(8.3334519073E-3f);
  p = p * r + vsplat(4.1665795894E-2f);
  p = p * r + vsplat(1.6666665459E-1f);
  p = p * r + vsplat(5.0000001201E-1f);
  vf y = p * (r * r) + r + vsplat(1.0f);
  vi e = (ni + isplat(127)) << 23;
  return y * (vf)e;
}

// 1 / x. AVX-512: rcp14 + one Newton step (~1 ulp, vs. a 16-lane divide that stalls the
// backward loop); elsewhere an exact divide.
#if REEF_ISA == 512
AI vf vrcp(vf x) {
  vf r = (vf)_mm512_rcp14_ps((__m512)x);
  return r * (2.f - x * r);
}
#else
AI vf vrcp(vf x) { return 1.f / x; }
#endif

// Copies the tile's K packed Gaussians (scattered over the depth-sorted array) into the
// contiguous scratch lpk, so the block loops below read them from L1/L2 by local index.
static void gather_tile(const float* pk, const int* tl, int K, float* lpk) {
  for (int k = 0; k < K; ++k) {
    if (k + 16 < K) __builtin_prefetch(pk + (long)tl[k + 16] * PK);
    const float* g = pk + (long)tl[k] * PK;
    float* o = lpk + (long)k * PK;
    for (int j = 0; j < PK; ++j) o[j] = g[j];
  }
}

// Which 4x4 blocks of the tile each Gaussian's alpha >= 1/255 box can reach; appends the
// Gaussian's position in the tile list to those blocks' lists, in tile-list (depth) order.
// blist: [16][K] (+16 ints of padding); bcount: [16] counts, then K + 16 ints of scratch.
// Pass 1: a 16-bit block mask per Gaussian (branch-free); pass 2: per block, compress the
// positions whose mask has that block's bit (AVX-512: vpcompressd, 16 at a time).
static void build_block_lists(const float* lpk, int K, float tile_x, float tile_y,
                              int* blist, int* bcount) {
  unsigned* mask = (unsigned*)(bcount + 16);
  // lane b = block b: the rectangle of its pixel centres
  vf bx0, by0;
  for (int l = 0; l < 16; ++l) {
    bx0[l] = tile_x + 4.f * (l & 3) + 0.5f;
    by0[l] = tile_y + 4.f * (l >> 2) + 0.5f;
  }
  const vf bx1 = bx0 + 3.f, by1 = by0 + 3.f;
  for (int k = 0; k < K; ++k) {
    const float* g = lpk + (long)k * PK;
    // block j covers pixel centres tile + 4j + 0.5 ... tile + 4j + 3.5
    float lox = g[0] - g[10] - tile_x - 0.5f, hix = g[0] + g[10] - tile_x - 0.5f;
    float loy = g[1] - g[11] - tile_y - 0.5f, hiy = g[1] + g[11] - tile_y - 0.5f;
    int jx0 = (int)__builtin_ceilf((lox - 3.f) * 0.25f), jx1 = (int)__builtin_floorf(hix * 0.25f);
    int jy0 = (int)__builtin_ceilf((loy - 3.f) * 0.25f), jy1 = (int)__builtin_floorf(hiy * 0.25f);
    jx0 = jx0 < 0 ? 0 : jx0; jy0 = jy0 < 0 ? 0 : jy0;
    jx1 = jx1 > 3 ? 3 : jx1; jy1 = jy1 > 3 ? 3 : jy1;
    unsigned cols = jx1 >= jx0 ? (2u << jx1) - (1u << jx0) : 0u;               // bits jx0..jx1
    unsigned rows = jy1 >= jy0 ? ((1u << (4 * jy1 + 4)) - (1u << (4 * jy0))) & 0x1111u : 0u;
    unsigned box = cols * rows;  // = OR over rows jy of cols << 4 jy (no carries)
    // drop the blocks whose nearest pixel centre is outside the ellipse (see qcut, lmin)
    vf ddx = vmax(vmax(bx0 - g[0], g[0] - bx1), vf{});
    vf ddy = vmax(vmax(by0 - g[1], g[1] - by1), vf{});
    vi far = g[13] * (ddx * ddx + ddy * ddy) > g[12];
    mask[k] = box & ~lane_bits(far);
  }
  for (int k = K; k < K + 16; ++k) mask[k] = 0;
#if REEF_ISA == 512
  for (int b = 0; b < 16; ++b) {
    int* out = blist + b * K;
    int c = 0;
    const __m512i bit = _mm512_set1_epi32(1 << b), step = _mm512_set1_epi32(16);
    __m512i kk = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    for (int k = 0; k < K; k += 16) {
      __m512i mv = _mm512_loadu_si512((const void*)(mask + k));
      __mmask16 sel = _mm512_test_epi32_mask(mv, bit);
      // compress in a register, store all 16 lanes: the tail spills into the next block's
      // area (written after this one) or the padding
      _mm512_storeu_si512((void*)(out + c), _mm512_maskz_compress_epi32(sel, kk));
      c += __builtin_popcount((unsigned)sel);
      kk = _mm512_add_epi32(kk, step);
    }
    bcount[b] = c;
  }
#else
  for (int b = 0; b < 16; ++b) {
    int* out = blist + b * K;
    int c = 0;
    for (int k = 0; k < K; ++k) {
      out[c] = k;  // branch-free: kept only when the bit is set
      c += (mask[k] >> b) & 1u;
    }
    bcount[b] = c;
  }
#endif
}

struct BlockPix {
  vf px, py;   // pixel centres
  vi inside;   // lane is inside the image
  int idx[16]; // pixel index y * W + x (valid where inside)
};

AI void block_pixels(int x0, int y0, int W, int H, BlockPix& bp) {
  for (int l = 0; l < 16; ++l) {
    int x = x0 + (l & 3), y = y0 + (l >> 2);
    bp.px[l] = (float)x + 0.5f;
    bp.py[l] = (float)y + 0.5f;
    bool in = x < W && y < H;
    bp.inside[l] = in ? -1 : 0;
    bp.idx[l] = in ? y * W + x : 0;
  }
}

// Forward over one tile: tl = this tile's depth-sorted list of packed-Gaussian ids (K).
// Writes color [H*W*3], depth, alpha, t_final, last (index into the block list).
void tile_forward(const float* pk, const int* tl, int K, int tile_px, int tile_py, int W, int H,
                  const float* bg, float* color, float* depth, float* alpha, float* t_final,
                  int* last, int* blist, int* bcount, float* lpk) {
  gather_tile(pk, tl, K, lpk);
  build_block_lists(lpk, K, (float)tile_px, (float)tile_py, blist, bcount);
  for (int b = 0; b < 16; ++b) {
    int x0 = tile_px + 4 * (b & 3), y0 = tile_py + 4 * (b >> 2);
    if (x0 >= W || y0 >= H) continue;
    BlockPix bp;
    block_pixels(x0, y0, W, H, bp);
    vf T = vsplat(1.f), c0 = {}, c1 = {}, c2 = {}, d = {}, a = {};
    vi lastv = isplat(-1), done = ~bp.inside;
    const int* L = blist + b * K;
    const int M = bcount[b];
    for (int m = 0; m < M; ++m) {
      const float* g = lpk + (long)L[m] * PK;
      vf dx = bp.px - g[0], dy = bp.py - g[1];
      vf q = g[2] * dx * dx + 2.f * g[3] * dx * dy + g[4] * dy * dy;
      vf al = vmin(vsplat(ALPHA_MAX_F), g[5] * vexp(-0.5f * q));
      vi ok = (al >= ALPHA_MIN_F) & (q >= 0.f) & ~done;
      if (!any_lane(ok)) continue;
      vf tn = T * (1.f - al);
      vi stop = ok & (tn < T_MIN_F);
      done |= stop;
      ok &= ~stop;
      vf w = ok ? al * T : vf{};
      c0 += w * g[6]; c1 += w * g[7]; c2 += w * g[8];
      d += w * g[9];
      a += w;
      T = ok ? tn : T;
      lastv = ok ? isplat(m) : lastv;
      if (!any_lane(~done)) break;
    }
    for (int l = 0; l < 16; ++l) {
      if (!bp.inside[l]) continue;
      int p = bp.idx[l];
      color[3 * p + 0] = c0[l] + T[l] * bg[0];
      color[3 * p + 1] = c1[l] + T[l] * bg[1];
      color[3 * p + 2] = c2[l] + T[l] * bg[2];
      depth[p] = d[l];
      alpha[p] = a[l];
      t_final[p] = T[l];
      last[p] = lastv[l];
    }
  }
}

// Backward over one tile; accumulates into the tile's pair slots grad[(k) * NG + j],
// j = (u, v, A, B, C, opacity, r, g, b, z).
// blk + boff[b]: block b's list, as built (and saved) by the forward.
// Zeroes the tile's K slots first (cache-hot here, instead of one big cold memset).
void tile_backward(const float* pk, const int* tl, int K, int tile_px, int tile_py, int W, int H,
                   const float* bg, const float* g_color, const float* g_depth,
                   const float* g_alpha, const float* t_final, const int* last, float* grad,
                   const int* blk, const int* boff, float* lpk) {
  gather_tile(pk, tl, K, lpk);
  for (long k = 0; k < (long)K * NG; k += 16) *(vfu*)(grad + k) = vf{};
  for (int b = 0; b < 16; ++b) {
    int x0 = tile_px + 4 * (b & 3), y0 = tile_py + 4 * (b >> 2);
    if (x0 >= W || y0 >= H) continue;
    BlockPix bp;
    block_pixels(x0, y0, W, H, bp);
    vf gc0, gc1, gc2, gd, ga, T;
    vi lastv;
    for (int l = 0; l < 16; ++l) {
      int p = bp.idx[l];
      bool in = bp.inside[l] != 0;
      gc0[l] = in ? g_color[3 * p] : 0.f;
      gc1[l] = in ? g_color[3 * p + 1] : 0.f;
      gc2[l] = in ? g_color[3 * p + 2] : 0.f;
      gd[l] = (in && g_depth) ? g_depth[p] : 0.f;  // null: no gradient for that output
      ga[l] = (in && g_alpha) ? g_alpha[p] : 0.f;
      T[l] = in ? t_final[p] : 1.f;
      lastv[l] = in ? last[p] : -1;
    }
    // dL/da_k from the background and alpha outputs: T_N / (1 - a_k) (g_alpha - bg . g_color)
    const vf gtn = T * (ga - (bg[0] * gc0 + bg[1] * gc1 + bg[2] * gc2));
    vf s0 = {}, s1 = {}, s2 = {}, sz = {};
    const int* L = blk + boff[b];
    for (int m = hmax(lastv); m >= 0; --m) {
      const float* g = lpk + (long)L[m] * PK;
      vf dx = bp.px - g[0], dy = bp.py - g[1];
      vf q = g[2] * dx * dx + 2.f * g[3] * dx * dy + g[4] * dy * dy;
      vf G = vexp(-0.5f * q);
      vf raw = g[5] * G;
      vf al = vmin(vsplat(ALPHA_MAX_F), raw);
      vi ok = (al >= ALPHA_MIN_F) & (q >= 0.f) & (isplat(m) <= lastv);
      if (!any_lane(ok)) continue;
      vf one_m = 1.f - al;
      vf inv = vrcp(one_m);
      T = ok ? T * inv : T;  // T_k, before Gaussian k
      vf w = ok ? al * T : vf{};
      vf gal = T * ((g[6] - s0) * gc0 + (g[7] - s1) * gc1 + (g[8] - s2) * gc2 +
                    (g[9] - sz) * gd) + gtn * inv;
      s0 = ok ? al * g[6] + one_m * s0 : s0;
      s1 = ok ? al * g[7] + one_m * s1 : s1;
      s2 = ok ? al * g[8] + one_m * s2 : s2;
      sz = ok ? al * g[9] + one_m * sz : sz;
      gal = (ok & (raw <= ALPHA_MAX_F)) ? gal : vf{};  // clamp: zero gradient (autograd)
      // dL/dq = -0.5 gqa, q = d^T conic d. The power-of-two factors of the conic gradients
      // (-0.5, -1, -0.5) are applied after the reduction (raster_backward): scaling by a
      // power of two is exact, so the sums are bit-for-bit those of the scaled terms.
      vf gqa = gal * al;
      // Sum the 10 per-lane gradient vectors across lanes at once (transpose-reduce) and
      // add them to the Gaussian's 16-float slot with one vector add.
      vf r = reduce10(gqa * (g[2] * dx + g[3] * dy),  // dL/du = -2 dL/dq (A dx + B dy)
                      gqa * (g[3] * dx + g[4] * dy),  // dL/dv
                      gqa * dx * dx, gqa * dx * dy, gqa * dy * dy,  // x (-0.5, -1, -0.5): dA, dB, dC
                      gal * G,                               // d alpha / d opacity
                      w * gc0, w * gc1, w * gc2, w * gd);    // colours, depth
      vfu* gr = (vfu*)(grad + (long)L[m] * NG);
      *gr += r;
    }
  }
}

#undef AI
#undef REEF_ISA
