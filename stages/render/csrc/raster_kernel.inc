// Per-tile rasterisation kernels: LANES pixels per vector (a 4x4 block is 16 / LANES sub-blocks).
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

// Native vector width of each variant: 16 float lanes (AVX-512), 8 (AVX2), 4 (SSE2). A 4x4
// pixel block is processed as 16 / LANES sub-blocks of LANES pixels. (One 16-lane type for
// every ISA was tried first: below AVX-512 GCC keeps vectors wider than the hardware's in
// memory and scalarises their compares; the AVX2 kernels then ran 6-23x slower than the
// AVX-512 ones, slower even than SSE2.)
#if REEF_ISA == 512
#define LANES 16
#elif REEF_ISA == 2
#define LANES 8
#else
#define LANES 4
#endif
#define SUBS (16 / LANES)  // sub-blocks per 4x4 block
typedef float vf __attribute__((vector_size(4 * LANES)));
typedef int vi __attribute__((vector_size(4 * LANES)));
typedef float vfu __attribute__((vector_size(4 * LANES), aligned(4)));  // unaligned access

AI vf vsplat(float x) { return vf{} + x; }
AI vi isplat(int x) { return vi{} + x; }
AI vf vload(const float* p) { return *(const vfu*)p; }
AI void vstore(float* p, vf x) { *(vfu*)p = x; }

// Lane-wise compares (-1 / 0 per lane) and selects.
AI vi vlt(vf a, vf b) { return a < b; }
AI vi vle(vf a, vf b) { return a <= b; }
AI vi vgt(vf a, vf b) { return a > b; }
AI vi vge(vf a, vf b) { return a >= b; }
AI vi vne(vf a, vf b) { return a != b; }
AI vi ile(vi a, vi b) { return a <= b; }
AI vi igt(vi a, vi b) { return a > b; }
AI vi vlt(vf a, float b) { return vlt(a, vsplat(b)); }
AI vi vle(vf a, float b) { return vle(a, vsplat(b)); }
AI vi vgt(vf a, float b) { return vgt(a, vsplat(b)); }
AI vi vge(vf a, float b) { return vge(a, vsplat(b)); }
AI vi vne(vf a, float b) { return vne(a, vsplat(b)); }
AI vf vsel(vi m, vf a, vf b) { return m ? a : b; }
AI vi vseli(vi m, vi a, vi b) { return m ? a : b; }
AI vf vmin(vf a, vf b) { return vsel(vlt(a, b), a, b); }
AI vf vmax(vf a, vf b) { return vsel(vgt(a, b), a, b); }

#if REEF_ISA == 512
AI unsigned lane_bits(vi m) { return _mm512_test_epi32_mask((__m512i)m, (__m512i)m); }
AI float hsum(vf x) { return _mm512_reduce_add_ps((__m512)x); }
AI int hmax(vi x) { return _mm512_reduce_max_epi32((__m512i)x); }
AI vf vsqrt(vf x) { return (vf)_mm512_sqrt_ps((__m512)x); }
#elif REEF_ISA == 2
AI unsigned lane_bits(vi m) { return (unsigned)_mm256_movemask_ps((__m256)m); }
AI float hsum(vf x) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128((__m256)x), _mm256_extractf128_ps((__m256)x, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  return _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps(s, s, 1)));
}
AI vf vsqrt(vf x) { return (vf)_mm256_sqrt_ps((__m256)x); }
#else
AI unsigned lane_bits(vi m) { return (unsigned)_mm_movemask_ps((__m128)m); }
AI float hsum(vf x) {
  __m128 s = (__m128)x;
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  return _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps(s, s, 1)));
}
AI vf vsqrt(vf x) { return (vf)_mm_sqrt_ps((__m128)x); }
#endif
#if REEF_ISA != 512
AI int hmax(vi x) {
  int s = x[0];
  for (int l = 1; l < LANES; ++l) s = x[l] > s ? x[l] : s;
  return s;
}
#endif
AI bool any_lane(vi m) { return lane_bits(m) != 0; }

// Adds the lane sums of 10 vectors w0..w9 to slot[0..9] (a 16-float gradient slot, 10..15
// padding): a transpose-reduce ("add two vectors' halves, packing both into one", log2
// LANES levels) whose output lanes are the 10 sums in order.
#if REEF_ISA == 512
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
// the lane for v_j comes out at position j when pairs are formed in this nested order.
AI void add_lane_sums10(float* slot, vf v0, vf v1, vf v2, vf v3, vf v4, vf v5, vf v6, vf v7,
                        vf v8, vf v9) {
  const vf z = {};
  vf a01 = pack_add(v0, v1, 0), a23 = pack_add(v2, v3, 0), a45 = pack_add(v4, v5, 0),
     a67 = pack_add(v6, v7, 0), a89 = pack_add(v8, v9, 0);
  vf b0 = pack_add(a01, a23, 1), b1 = pack_add(a45, a67, 1), b2 = pack_add(a89, z, 1);
  vf c0 = pack_add(b0, b1, 2), c1 = pack_add(b2, z, 2);
  vstore(slot, vload(slot) + pack_add(c0, c1, 3));
}
#elif REEF_ISA == 2
// 8 lanes: pa -> lane i = a_i + a_{i+4} (i < 4), then b's; pb -> two partials per input;
// pc -> totals in the order [v0 v2 v4 v6 v1 v3 v5 v7], so inputs go in as
// (w0 w4 w1 w5 w2 w6 w3 w7) and come out as w0..w7. w8, w9: hsum.
AI vf pa8(vf a, vf b) {
  return __builtin_shufflevector(a, b, 0, 1, 2, 3, 8, 9, 10, 11) +
         __builtin_shufflevector(a, b, 4, 5, 6, 7, 12, 13, 14, 15);
}
AI vf pb8(vf x, vf y) {
  return __builtin_shufflevector(x, y, 0, 1, 8, 9, 4, 5, 12, 13) +
         __builtin_shufflevector(x, y, 2, 3, 10, 11, 6, 7, 14, 15);
}
AI vf pc8(vf x, vf y) {
  return __builtin_shufflevector(x, y, 0, 2, 8, 10, 4, 6, 12, 14) +
         __builtin_shufflevector(x, y, 1, 3, 9, 11, 5, 7, 13, 15);
}
AI void add_lane_sums10(float* slot, vf w0, vf w1, vf w2, vf w3, vf w4, vf w5, vf w6, vf w7,
                        vf w8, vf w9) {
  vf r = pc8(pb8(pa8(w0, w4), pa8(w1, w5)), pb8(pa8(w2, w6), pa8(w3, w7)));
  vstore(slot, vload(slot) + r);
  slot[8] += hsum(w8);
  slot[9] += hsum(w9);
}
#else
// 4 lanes: pa -> [a0+a2, a1+a3, b0+b2, b1+b3]; pb -> [a, b, c, d] totals.
AI vf pa4(vf a, vf b) {
  return __builtin_shufflevector(a, b, 0, 1, 4, 5) + __builtin_shufflevector(a, b, 2, 3, 6, 7);
}
AI vf pb4(vf x, vf y) {
  return __builtin_shufflevector(x, y, 0, 2, 4, 6) + __builtin_shufflevector(x, y, 1, 3, 5, 7);
}
AI void add_lane_sums10(float* slot, vf w0, vf w1, vf w2, vf w3, vf w4, vf w5, vf w6, vf w7,
                        vf w8, vf w9) {
  const vf z = {};
  vstore(slot, vload(slot) + pb4(pa4(w0, w1), pa4(w2, w3)));
  vstore(slot + 4, vload(slot + 4) + pb4(pa4(w4, w5), pa4(w6, w7)));
  vstore(slot + 8, vload(slot + 8) + pb4(pa4(w8, w9), z));
}
#endif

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

// ---------------------------------------------------------------- projection -----------
// EWA projection of LANES Gaussians per vector (model and citations: render_cpu.cpp
// project_forward). Same expression order as reference.project_reference and no FMA
// contraction, and IEEE division / sqrt are exactly rounded in every lane, so the result is
// bit-identical to the scalar formulas (and to the reference on the same inputs).
// Lane-wise clamp: x < lo ? lo : (x > hi ? hi : x) (NaN stays NaN, as in the reference)
AI vf vclamp(vf x, float lo, float hi) {
  return vsel(vlt(x, lo), vsplat(lo), vsel(vgt(x, hi), vsplat(hi), x));
}
// floor / ceil through an int conversion (no roundps before SSE4.1); exact for |x| < 1e9,
// and callers clamp the result to [0, tiles] anyway
AI vf vfloor(vf x) {
  x = vclamp(x, -1e9f, 1e9f);
  vf f = __builtin_convertvector(__builtin_convertvector(x, vi), vf);
  return vsel(vlt(x, f), f - 1.f, f);
}
AI vf vceil(vf x) {
  x = vclamp(x, -1e9f, 1e9f);
  vf f = __builtin_convertvector(__builtin_convertvector(x, vi), vf);
  return vsel(vgt(x, f), f + 1.f, f);
}

struct ProjIn {  // Gaussians i0 .. i0 + n - 1 (lanes >= n repeat Gaussian i0)
  vf mx, my, mz, sc;
};
AI void load_means(const float* m, const float* s2, long i0, int n, ProjIn& in) {
  for (int l = 0; l < LANES; ++l) {
    long i = i0 + (l < n ? l : 0);
    in.mx[l] = m[3 * i]; in.my[l] = m[3 * i + 1]; in.mz[l] = m[3 * i + 2];
    in.sc[l] = s2[i];
  }
}

void project_fwd(const float* m, const float* s2, const float* r, const float* tt,
                 const ProjCam& k, long lo, long hi, float* o2, float* oc, float* od,
                 int* orad) {
  const float tiles_x = (float)((k.W + TILE - 1) / TILE);
  const float tiles_y = (float)((k.H + TILE - 1) / TILE);
  for (long i0 = lo; i0 < hi; i0 += LANES) {
    const int n = hi - i0 < LANES ? (int)(hi - i0) : LANES;
    ProjIn in;
    load_means(m, s2, i0, n, in);
    vf x = r[0] * in.mx + r[1] * in.my + r[2] * in.mz + tt[0];
    vf y = r[3] * in.mx + r[4] * in.my + r[5] * in.mz + tt[1];
    vf z = r[6] * in.mx + r[7] * in.my + r[8] * in.mz + tt[2];
    vi ok = vge(z, k.near_) & vle(z, k.far_);
    vf xz = x / z, yz = y / z;
    vf a = vclamp(xz, -k.lxn, k.lxp), b = vclamp(yz, -k.lyn, k.lyp);
    vf u = k.fx * xz + k.cx, v = k.fy * yz + k.cy;
    vf kk = in.sc / (z * z);
    vf sxx = kk * k.fx2 * (1.f + a * a) + 0.3f;
    vf sxy = kk * k.fx * k.fy * a * b;
    vf syy = kk * k.fy2 * (1.f + b * b) + 0.3f;
    vf det = sxx * syy - sxy * sxy;
    vf cA = syy / det, cB = -sxy / det, cC = sxx / det;
    vf mid = 0.5f * (sxx + syy);
    vf e = mid * mid - det;
    vf lam = mid + vsqrt(vsel(vlt(e, 0.1f), vsplat(0.1f), e));  // std::max(e, 0.1f)
    vf rad = vceil(3.f * vsqrt(lam));
    vf x0 = vclamp(vfloor((u - rad) / TILE), 0.f, tiles_x);
    vf x1 = vclamp(vceil((u + rad) / TILE), 0.f, tiles_x);
    vf y0 = vclamp(vfloor((v - rad) / TILE), 0.f, tiles_y);
    vf y1 = vclamp(vceil((v + rad) / TILE), 0.f, tiles_y);
    vi on = vgt(x1, x0) & vgt(y1, y0);
    vi radi = __builtin_convertvector(rad, vi);
    for (int l = 0; l < n; ++l) {
      long i = i0 + l;
      bool in_range = ok[l] != 0;
      o2[2 * i] = in_range ? u[l] : 0.f; o2[2 * i + 1] = in_range ? v[l] : 0.f;
      oc[3 * i] = in_range ? cA[l] : 0.f; oc[3 * i + 1] = in_range ? cB[l] : 0.f;
      oc[3 * i + 2] = in_range ? cC[l] : 0.f;
      od[i] = in_range ? z[l] : 0.f;
      orad[i] = (in_range && on[l]) ? radi[l] : 0;
    }
  }
}

// Chain rule of project_fwd for Gaussians [lo, hi); adds dL/dR (9, row-major) and dL/dt
// (3) into acc (double, summed per LANES-Gaussian chunk in float first).
void project_bwd(const float* m, const float* s2, const float* r, const float* tt,
                 const ProjCam& k, long lo, long hi, const float* g2, const float* gc,
                 const float* gz, float* gm, float* gl, double* acc) {
  const float fx2 = k.fx2, fy2 = k.fy2, fxy = k.fx * k.fy;
  for (long i0 = lo; i0 < hi; i0 += LANES) {
    const int n = hi - i0 < LANES ? (int)(hi - i0) : LANES;
    ProjIn in;
    load_means(m, s2, i0, n, in);
    vf gA, gB, gC, gu, gv, gzz0;
    vi lane_ok;
    for (int l = 0; l < LANES; ++l) {
      long i = i0 + (l < n ? l : 0);
      gA[l] = gc[3 * i]; gB[l] = gc[3 * i + 1]; gC[l] = gc[3 * i + 2];
      gu[l] = g2[2 * i]; gv[l] = g2[2 * i + 1]; gzz0[l] = gz[i];
      lane_ok[l] = l < n ? -1 : 0;
    }
    vf x = r[0] * in.mx + r[1] * in.my + r[2] * in.mz + tt[0];
    vf y = r[3] * in.mx + r[4] * in.my + r[5] * in.mz + tt[1];
    vf z = r[6] * in.mx + r[7] * in.my + r[8] * in.mz + tt[2];
    vi nonzero = vne(gA, 0.f) | vne(gB, 0.f) | vne(gC, 0.f) | vne(gu, 0.f) | vne(gv, 0.f) |
                 vne(gzz0, 0.f);
    vi ok = lane_ok & vge(z, k.near_) & vle(z, k.far_) & nonzero;
    vf xz = x / z, yz = y / z;
    vi ina = vge(xz, -k.lxn) & vle(xz, k.lxp), inb = vge(yz, -k.lyn) & vle(yz, k.lyp);
    vf a = vclamp(xz, -k.lxn, k.lxp), b = vclamp(yz, -k.lyn, k.lyp);
    vf kk = in.sc / (z * z);
    vf sxx = kk * fx2 * (1.f + a * a) + 0.3f;
    vf sxy = kk * k.fx * k.fy * a * b;
    vf syy = kk * fy2 * (1.f + b * b) + 0.3f;
    vf det = sxx * syy - sxy * sxy;
    vf idet = 1.f / det;
    // conic = (syy, -sxy, sxx) / det
    vf gdet = -(gA * syy - gB * sxy + gC * sxx) * idet * idet;
    vf gsxx = gC * idet + gdet * syy;
    vf gsyy = gA * idet + gdet * sxx;
    vf gsxy = -gB * idet - 2.f * gdet * sxy;
    vf gk = gsxx * fx2 * (1.f + a * a) + gsxy * fxy * a * b + gsyy * fy2 * (1.f + b * b);
    vf ga = gsxx * kk * fx2 * 2.f * a + gsxy * kk * fxy * b;
    vf gb = gsyy * kk * fy2 * 2.f * b + gsxy * kk * fxy * a;
    vf gls = gk / (z * z);                              // k = scale2 / z^2
    vf gxz = k.fx * gu + vsel(ina, ga, vf{});             // u = fx x/z + cx; a = clamp(x/z)
    vf gyz = k.fy * gv + vsel(inb, gb, vf{});
    vf gzz = gzz0 - 2.f * kk / z * gk - (gxz * xz + gyz * yz) / z;
    vf gx = gxz / z, gy = gyz / z;
    gx = vsel(ok, gx, vf{}); gy = vsel(ok, gy, vf{});
    gzz = vsel(ok, gzz, vf{}); gls = vsel(ok, gls, vf{});
    vf gmx = r[0] * gx + r[3] * gy + r[6] * gzz;  // R^T g_p
    vf gmy = r[1] * gx + r[4] * gy + r[7] * gzz;
    vf gmz = r[2] * gx + r[5] * gy + r[8] * gzz;
    for (int l = 0; l < n; ++l) {
      long i = i0 + l;
      gm[3 * i] = gmx[l]; gm[3 * i + 1] = gmy[l]; gm[3 * i + 2] = gmz[l]; gl[i] = gls[l];
    }
    // dL/dR = sum g_p m^T, dL/dt = sum g_p (lanes >= n and culled lanes carry g_p = 0)
    const vf gp[3] = {gx, gy, gzz};
    const vf mm[3] = {in.mx, in.my, in.mz};
    for (int row = 0; row < 3; ++row) {
      for (int col = 0; col < 3; ++col) acc[3 * row + col] += (double)hsum(gp[row] * mm[col]);
      acc[9 + row] += (double)hsum(gp[row]);
    }
  }
}

// ---------------------------------------------------------------- culling ---------------
// ln(x) for positive normal x: Cephes logf (x = m 2^e, m in [sqrt(1/2), sqrt(2)), degree-8
// polynomial in m - 1), ~1 ulp. Only used for the conservative cull bound below.
AI vf vlog(vf x) {
  vi bits = (vi)x;
  vi e = ((bits >> 23) & 0xff) - 126;
  vf m = (vf)((bits & (int)0x807fffff) | 0x3f000000);  // [0.5, 1)
  vi small = vlt(m, 0.707106781186547524f);
  vf fe = __builtin_convertvector(e, vf);
  fe = vsel(small, fe - 1.f, fe);
  m = vsel(small, m + m - 1.f, m - 1.f);
  vf z = m * m;
  vf y = vsplat(7.0376836292E-2f);
  y = y * m - 1.1514610310E-1f;
  y = y * m + 1.1676998740E-1f;
  y = y * m - 1.2420140846E-1f;
  y = y * m + 1.4249322787E-1f;
  y = y * m - 1.6668057665E-1f;
  y = y * m + 2.0000714765E-1f;
  y = y * m - 2.4999993993E-1f;
  y = y * m + 3.3333331174E-1f;
  y = y * m * z;
  y = y - 2.12194440e-4f * fe;
  y = y - 0.5f * z;
  return m + y + 0.693359375f * fe;
}

// Step 1 of raster_forward for Gaussians [lo, hi), LANES per vector: which are kept, and
// each kept one's packed record rec[i * PK] (layout PK in render_cpu.cpp; slots 14 / 15
// hold the tile rectangle x0 | x1 << 16 and y0 | y1 << 16 as int bits).
// Tile rectangle = the 3-sigma rect (reference.tile_rects) intersected with the box where
// alpha >= 1/255 can hold: o exp(-q/2) >= 1/255 <=> q <= qmax = 2 ln(255 o), whose ellipse
// has half-widths sqrt(qmax Sigma_xx), sqrt(qmax Sigma_yy); widened by 0.1 % + 0.01 px so
// the cull stays conservative under the ~1 ulp error of vlog (exact cull otherwise).
// Block cull data (build_block_lists): q(d) >= lmin |d|^2 with lmin the smallest eigenvalue
// of the conic (shrunk by 1e-4 of its scale), against qcut = qmax + 1 % (+ 1e-3).
void cull_pack(const float* m2, const float* cn, const float* op, const float* cl,
               const float* dp, const int* rd, long lo, long hi, int tiles_x, int tiles_y,
               float* rec, unsigned char* keep) {
  const float tx = (float)tiles_x, ty = (float)tiles_y;
  for (long i0 = lo; i0 < hi; i0 += LANES) {
    const int n = hi - i0 < LANES ? (int)(hi - i0) : LANES;
    vf u, v, A, B, C, o, r;
    vi rdi;
    for (int l = 0; l < LANES; ++l) {
      long i = i0 + (l < n ? l : 0);
      u[l] = m2[2 * i]; v[l] = m2[2 * i + 1];
      A[l] = cn[3 * i]; B[l] = cn[3 * i + 1]; C[l] = cn[3 * i + 2];
      o[l] = op[i]; rdi[l] = rd[i];
    }
    r = __builtin_convertvector(rdi, vf);
    vi ok = igt(rdi, isplat(0)) & vge(o, ALPHA_MIN_F);
    vf qmax = 2.f * vlog(vsel(ok, 255.f * o, vsplat(1.f)));
    vf idet = 1.f / (A * C - B * B);
    vf qx = qmax * C * idet, qy = qmax * A * idet;
    vf e_x = vsqrt(vsel(vgt(qx, 0.f), qx, vf{})) * 1.001f + 0.01f;  // std::max(0, q): NaN -> 0
    vf e_y = vsqrt(vsel(vgt(qy, 0.f), qy, vf{})) * 1.001f + 0.01f;
    vf x0 = vclamp(vfloor((u - r) / TILE), 0.f, tx);
    vf x1 = vclamp(vceil((u + r) / TILE), 0.f, tx);
    vf y0 = vclamp(vfloor((v - r) / TILE), 0.f, ty);
    vf y1 = vclamp(vceil((v + r) / TILE), 0.f, ty);
    x0 = vmax(x0, vclamp(vfloor((u - e_x - 0.5f) / TILE), 0.f, tx));
    x1 = vmin(x1, vclamp(vfloor((u + e_x - 0.5f) / TILE) + 1.f, 0.f, tx));
    y0 = vmax(y0, vclamp(vfloor((v - e_y - 0.5f) / TILE), 0.f, ty));
    y1 = vmin(y1, vclamp(vfloor((v + e_y - 0.5f) / TILE) + 1.f, 0.f, ty));
    ok &= vgt(x1, x0) & vgt(y1, y0);
    vf mid = 0.5f * (A + C), hd = 0.5f * (A - C);
    vf lmin = mid - vsqrt(hd * hd + B * B) - 1e-4f * vmax(mid, -mid);
    lmin = vsel(vgt(lmin, 0.f), lmin, vf{});
    vf qcut = qmax * 1.01f + 1e-3f;
    vi rx = __builtin_convertvector(x0, vi) | (__builtin_convertvector(x1, vi) << 16);
    vi ry = __builtin_convertvector(y0, vi) | (__builtin_convertvector(y1, vi) << 16);
    vf rxf = (vf)rx, ryf = (vf)ry;
    for (int l = 0; l < n; ++l) {
      long i = i0 + l;
      keep[i] = ok[l] ? 1 : 0;
      if (!ok[l]) continue;
      float* g = rec + i * PK;
      g[0] = u[l]; g[1] = v[l]; g[2] = A[l]; g[3] = B[l]; g[4] = C[l]; g[5] = o[l];
      g[6] = cl[3 * i]; g[7] = cl[3 * i + 1]; g[8] = cl[3 * i + 2]; g[9] = dp[i];
      g[10] = e_x[l]; g[11] = e_y[l]; g[12] = qcut[l]; g[13] = lmin[l];
      g[14] = rxf[l]; g[15] = ryf[l];
    }
  }
}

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
  // lane l of chunk c = block c * LANES + l: the rectangle of its pixel centres
  vf bx0[SUBS], by0[SUBS], bx1[SUBS], by1[SUBS];
  for (int c = 0; c < SUBS; ++c) {
    for (int l = 0; l < LANES; ++l) {
      int blk = c * LANES + l;
      bx0[c][l] = tile_x + 4.f * (blk & 3) + 0.5f;
      by0[c][l] = tile_y + 4.f * (blk >> 2) + 0.5f;
    }
    bx1[c] = bx0[c] + 3.f;
    by1[c] = by0[c] + 3.f;
  }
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
    unsigned far_bits = 0;
    for (int c = 0; c < SUBS; ++c) {
      vf ddx = vmax(vmax(bx0[c] - g[0], g[0] - bx1[c]), vf{});
      vf ddy = vmax(vmax(by0[c] - g[1], g[1] - by1[c]), vf{});
      far_bits |= lane_bits(vgt(g[13] * (ddx * ddx + ddy * ddy), g[12])) << (c * LANES);
    }
    mask[k] = box & ~far_bits;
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
  vf px, py;       // pixel centres
  vi inside;       // lane is inside the image
  int idx[LANES];  // pixel index y * W + x (valid where inside)
};

// Sub-block h of the 4x4 block at (x0, y0): its pixels h * LANES + l, row-major in the block.
AI void block_pixels(int x0, int y0, int h, int W, int H, BlockPix& bp) {
  for (int l = 0; l < LANES; ++l) {
    int j = h * LANES + l;
    int x = x0 + (j & 3), y = y0 + (j >> 2);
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
    const int* L = blist + b * K;
    const int M = bcount[b];
    for (int h = 0; h < SUBS; ++h) {
      BlockPix bp;
      block_pixels(x0, y0, h, W, H, bp);
      if (!any_lane(bp.inside)) continue;
      vf T = vsplat(1.f), c0 = {}, c1 = {}, c2 = {}, d = {}, a = {};
      vi lastv = isplat(-1), done = ~bp.inside;
      for (int m = 0; m < M; ++m) {
        const float* g = lpk + (long)L[m] * PK;
        vf dx = bp.px - g[0], dy = bp.py - g[1];
        vf q = g[2] * dx * dx + 2.f * g[3] * dx * dy + g[4] * dy * dy;
        vf al = vmin(vsplat(ALPHA_MAX_F), g[5] * vexp(-0.5f * q));
        vi ok = vge(al, ALPHA_MIN_F) & vge(q, 0.f) & ~done;
        if (!any_lane(ok)) continue;
        vf tn = T * (1.f - al);
        vi stop = ok & vlt(tn, T_MIN_F);
        done |= stop;
        ok &= ~stop;
        vf w = vsel(ok, al * T, vf{});
        c0 += w * g[6]; c1 += w * g[7]; c2 += w * g[8];
        d += w * g[9];
        a += w;
        T = vsel(ok, tn, T);
        lastv = vseli(ok, isplat(m), lastv);
        if (!any_lane(~done)) break;
      }
      const vf o0 = c0 + T * bg[0], o1 = c1 + T * bg[1], o2 = c2 + T * bg[2];
      for (int l = 0; l < LANES; ++l) {
        if (!bp.inside[l]) continue;
        int p = bp.idx[l];
        color[3 * p + 0] = o0[l];
        color[3 * p + 1] = o1[l];
        color[3 * p + 2] = o2[l];
        depth[p] = d[l];
        alpha[p] = a[l];
        t_final[p] = T[l];
        last[p] = lastv[l];
      }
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
  for (long k = 0; k < (long)K * NG; k += LANES) vstore(grad + k, vf{});
  for (int b = 0; b < 16; ++b) {
    int x0 = tile_px + 4 * (b & 3), y0 = tile_py + 4 * (b >> 2);
    if (x0 >= W || y0 >= H) continue;
    const int* L = blk + boff[b];
    for (int h = 0; h < SUBS; ++h) {
      BlockPix bp;
      block_pixels(x0, y0, h, W, H, bp);
      if (!any_lane(bp.inside)) continue;
      vf gc0, gc1, gc2, gd, ga, T;
      vi lastv;
      for (int l = 0; l < LANES; ++l) {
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
      for (int m = hmax(lastv); m >= 0; --m) {
        const float* g = lpk + (long)L[m] * PK;
        vf dx = bp.px - g[0], dy = bp.py - g[1];
        vf q = g[2] * dx * dx + 2.f * g[3] * dx * dy + g[4] * dy * dy;
        vf G = vexp(-0.5f * q);
        vf raw = g[5] * G;
        vf al = vmin(vsplat(ALPHA_MAX_F), raw);
        vi ok = vge(al, ALPHA_MIN_F) & vge(q, 0.f) & ile(isplat(m), lastv);
        if (!any_lane(ok)) continue;
        vf one_m = 1.f - al;
        vf inv = vrcp(one_m);
        T = vsel(ok, T * inv, T);  // T_k, before Gaussian k
        vf w = vsel(ok, al * T, vf{});
        vf gal = T * ((g[6] - s0) * gc0 + (g[7] - s1) * gc1 + (g[8] - s2) * gc2 +
                      (g[9] - sz) * gd) + gtn * inv;
        s0 = vsel(ok, al * g[6] + one_m * s0, s0);
        s1 = vsel(ok, al * g[7] + one_m * s1, s1);
        s2 = vsel(ok, al * g[8] + one_m * s2, s2);
        sz = vsel(ok, al * g[9] + one_m * sz, sz);
        gal = vsel(ok & vle(raw, ALPHA_MAX_F), gal, vf{});  // clamp: zero gradient (autograd)
        // dL/dq = -0.5 gqa, q = d^T conic d. The power-of-two factors of the conic gradients
        // (-0.5, -1, -0.5) are applied after the reduction (raster_backward): scaling by a
        // power of two is exact, so the sums are bit-for-bit those of the scaled terms.
        vf gqa = gal * al;
        // Sum the 10 per-lane gradient vectors across lanes at once (transpose-reduce) into
        // the Gaussian's 16-float slot.
        add_lane_sums10(grad + (long)L[m] * NG,
                        gqa * (g[2] * dx + g[3] * dy),  // dL/du = -2 dL/dq (A dx + B dy)
                        gqa * (g[3] * dx + g[4] * dy),  // dL/dv
                        gqa * dx * dx, gqa * dx * dy, gqa * dy * dy,  // x (-0.5, -1, -0.5): dA, dB, dC
                        gal * G,                               // d alpha / d opacity
                        w * gc0, w * gc1, w * gc2, w * gd);    // colours, depth
      }
    }
  }
}

#undef AI
#undef LANES
#undef SUBS
#undef REEF_ISA
