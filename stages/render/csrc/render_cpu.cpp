// CPU backend of stages.render: EWA projection, tile binning, tile rasterisation, and the
// hand-written backward of each, for isotropic Gaussians (3DGS, Kerbl et al. 2023).
// Formulas mirror stages/render/reference.py line by line (the oracle); see there for
// citations. float32 only; OpenMP over Gaussians / tiles with an explicit thread count.
// Only the ATen headers it uses and torch's operator registry, not <torch/extension.h> (the
// whole C++ frontend plus pybind11): that header alone took 25 s of this file's 32 s compile
// (measured; g++ -O3, one core), and the build is on every fresh set-up's critical path.
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/full.h>
#include <ATen/ops/nonzero.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>
#include <omp.h>
#include <immintrin.h>
#include <malloc.h>

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <cstdio>
#include <cstring>
#include <memory>
#include <string>
#include <vector>


#define PK 16  // packed Gaussian: u v A B C opacity r g b z ex ey qcut lmin rect rect (64 B)
#define NG 16  // gradient slot: u v A B C opacity r g b z, padded to one vector
#define ALPHA_MAX_F 0.99f
#define ALPHA_MIN_F (1.0f / 255.0f)
#define T_MIN_F 1e-4f
#define TILE 16
#define BLK_CAP 6  // block-list ints reserved per (Gaussian, tile) pair (16 = worst case)

// Camera constants of the projection (plain struct: shared by every kernel variant).
struct ProjCam {
  float fx, fy, cx, cy, near_, far_, fx2, fy2;  // fx2 = fx^2 rounded once, as in Python
  int W, H;
  float lxp, lxn, lyp, lyn;  // FOV clamp limits of x/z, y/z (gsplat _persp_proj)
};

#if defined(__x86_64__) || defined(__i386__)
#define REEF_X86 1
#pragma GCC push_options
#pragma GCC target("avx512f,avx512dq,avx512vl,avx512bw,avx2,fma,bmi,bmi2,lzcnt,popcnt")
namespace k_avx512 {
#define REEF_ISA 512
#include "raster_kernel.inc"
}
#pragma GCC pop_options
#pragma GCC push_options
#pragma GCC target("avx2,fma,bmi,bmi2,lzcnt,popcnt")
namespace k_avx2 {
#define REEF_ISA 2
#include "raster_kernel.inc"
}
#pragma GCC pop_options
#endif
namespace k_generic {
#define REEF_ISA 0
#include "raster_kernel.inc"
}

namespace {

typedef void (*tile_fwd_t)(const float*, const int*, int, int, int, int, int, const float*,
                           float*, float*, float*, float*, int*, int*, int*, float*);
typedef void (*proj_fwd_t)(const float*, const float*, const float*, const float*,
                           const ProjCam&, long, long, float*, float*, float*, int*);
typedef void (*proj_bwd_t)(const float*, const float*, const float*, const float*,
                           const ProjCam&, long, long, const float*, const float*,
                           const float*, float*, float*, double*);
typedef void (*cull_t)(const float*, const float*, const float*, const float*, const float*,
                       const int*, long, long, int, int, float*, unsigned char*);
typedef void (*tile_bwd_t)(const float*, const int*, int, int, int, int, int, const float*,
                           const float*, const float*, const float*, const float*, const int*,
                           float*, const int*, const int*, float*);

struct Kernels {
  tile_fwd_t fwd;
  tile_bwd_t bwd;
  proj_fwd_t pfwd;
  proj_bwd_t pbwd;
  cull_t cull;
  std::string name;
};

Kernels pick(const std::string& want) {
#ifdef REEF_X86
  __builtin_cpu_init();
  bool has512 = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512dq") &&
                __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512bw");
  bool has2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
              __builtin_cpu_supports("bmi2");
  if ((want == "auto" || want == "avx512") && has512)
    return {k_avx512::tile_forward, k_avx512::tile_backward, k_avx512::project_fwd,
            k_avx512::project_bwd, k_avx512::cull_pack, "avx512"};
  if ((want == "auto" || want == "avx512" || want == "avx2") && has2)
    return {k_avx2::tile_forward, k_avx2::tile_backward, k_avx2::project_fwd,
            k_avx2::project_bwd, k_avx2::cull_pack, "avx2"};
#endif
  return {k_generic::tile_forward, k_generic::tile_backward, k_generic::project_fwd,
            k_generic::project_bwd, k_generic::cull_pack, "generic"};
}

Kernels g_kernels = pick("auto");

ProjCam make_cam(std::vector<double> c) {
  // c = fx fy cx cy width height near far
  ProjCam k;
  k.fx = c[0]; k.fy = c[1]; k.cx = c[2]; k.cy = c[3];
  k.W = (int)c[4]; k.H = (int)c[5]; k.near_ = c[6]; k.far_ = c[7];
  k.fx2 = (float)(c[0] * c[0]); k.fy2 = (float)(c[1] * c[1]);
  double tx = 0.5 * c[4] / c[0], ty = 0.5 * c[5] / c[1];
  k.lxp = (c[4] - c[2]) / c[0] + 0.3 * tx;
  k.lxn = c[2] / c[0] + 0.3 * tx;
  k.lyp = (c[5] - c[3]) / c[1] + 0.3 * ty;
  k.lyn = c[3] / c[1] + 0.3 * ty;
  return k;
}

void check_f32(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.scalar_type() == at::kFloat, name, " must be float32, got ",
              t.scalar_type());
  TORCH_CHECK(t.is_contiguous() && t.device().is_cpu(), name, " must be a contiguous CPU tensor");
}

}  // namespace

// Threads for a pass over n Gaussians: one per 4096 (a parallel region costs more than the
// work below that), at most nthreads.
static inline int threads_for(int64_t n, int64_t nthreads) {
  return (int)std::max<int64_t>(1, std::min<int64_t>(nthreads, (n + 4095) / 4096));
}

// Contiguous static chunk [lo, hi) of n items for thread th of nt.
static inline void chunk(int64_t n, int th, int nt, int64_t& lo, int64_t& hi) {
  lo = n * th / nt;
  hi = n * (th + 1) / nt;
}

std::string set_isa(const std::string& want) {
  g_kernels = pick(want);
  return g_kernels.name;
}
std::string get_isa() { return g_kernels.name; }

// glibc malloc serves blocks >= M_MMAP_THRESHOLD (128 KiB until its dynamic adjustment
// kicks in) with fresh mmap()s and returns freed heap tops above M_TRIM_THRESHOLD to the
// kernel, so every render step page-faults its ~15 MB of buffers in anew (measured 790
// minor faults, ~2.4 ms of a 12.5 ms step at 320x180 / 30k). Raising both keeps freed
// blocks for reuse. Process-wide; returns false where mallopt refuses (or not glibc).
bool tune_malloc(int64_t mmap_threshold, int64_t trim_threshold) {
#ifdef __GLIBC__
  return mallopt(M_MMAP_THRESHOLD, (int)mmap_threshold) == 1 &&
         mallopt(M_TRIM_THRESHOLD, (int)trim_threshold) == 1;
#else
  (void)mmap_threshold; (void)trim_threshold;
  return false;
#endif
}

// ---------------------------------------------------------------- projection -----------
// p = R m + t; u = fx x/z + cx; Sigma2D = s^2 J J^T + 0.3 I (EWA, Zwicker 2002 eq. 31;
// Kerbl 2023 eq. 5); conic = Sigma2D^-1; radius = ceil(3 sqrt(lambda_max)).
// Expressions are written in the same order as reference.project_reference and compiled
// without FMA contraction, so the two give bit-identical results (the scale^2 = exp(2 ls)
// is computed by torch in the wrapper for the same reason).
std::vector<at::Tensor> project_forward(at::Tensor means, at::Tensor scale2,
                                           at::Tensor R, at::Tensor t,
                                           std::vector<double> cam, int64_t nthreads) {
  check_f32(means, "means"); check_f32(scale2, "scale2");
  check_f32(R, "R"); check_f32(t, "t");
  const ProjCam k = make_cam(cam);
  const int64_t N = means.size(0);
  auto opt = means.options();
  // empty, not zeros: torch's fill would be one more (intra-op) parallel region per call
  auto means2d = at::empty({N, 2}, opt);
  auto conics = at::empty({N, 3}, opt);
  auto depths = at::empty({N}, opt);
  auto radii = at::empty({N}, opt.dtype(at::kInt));
  const float* m = means.data_ptr<float>();
  const float* s2 = scale2.data_ptr<float>();
  const float* r = R.data_ptr<float>();
  const float* tt = t.data_ptr<float>();
  float* o2 = means2d.data_ptr<float>();
  float* oc = conics.data_ptr<float>();
  float* od = depths.data_ptr<float>();
  int* orad = radii.data_ptr<int>();
  const Kernels kern = g_kernels;
  const int nt = threads_for(N, nthreads);
#pragma omp parallel num_threads(nt)
  {
    int64_t lo, hi;
    chunk(N, omp_get_thread_num(), nt, lo, hi);
    kern.pfwd(m, s2, r, tt, k, lo, hi, o2, oc, od, orad);
  }
  return {means2d, conics, depths, radii};
}

// Hand-derived chain rule of project_forward (same expression order as reference.py).
std::vector<at::Tensor> project_backward(at::Tensor means, at::Tensor scale2,
                                            at::Tensor R, at::Tensor t,
                                            std::vector<double> cam, at::Tensor g_means2d,
                                            at::Tensor g_conics, at::Tensor g_depths,
                                            int64_t nthreads) {
  check_f32(g_means2d, "g_means2d"); check_f32(g_conics, "g_conics");
  check_f32(g_depths, "g_depths");
  const ProjCam k = make_cam(cam);
  const int64_t N = means.size(0);
  auto g_means = at::empty({N, 3}, means.options());
  auto g_ls = at::empty({N}, means.options());  // dL / d scale2
  const float* m = means.data_ptr<float>();
  const float* s2 = scale2.data_ptr<float>();
  const float* r = R.data_ptr<float>();
  const float* tt = t.data_ptr<float>();
  const float* g2 = g_means2d.data_ptr<float>();
  const float* gc = g_conics.data_ptr<float>();
  const float* gz = g_depths.data_ptr<float>();
  float* gm = g_means.data_ptr<float>();
  float* gl = g_ls.data_ptr<float>();
  const Kernels kern = g_kernels;
  const int nt = threads_for(N, nthreads);
  std::vector<double> acc(16 * nt, 0.0);  // per thread: dL/dR (9), dL/dt (3); 128 B apart
#pragma omp parallel num_threads(nt)
  {
    const int th = omp_get_thread_num();
    int64_t lo, hi;
    chunk(N, th, nt, lo, hi);
    double local[12] = {0};
    kern.pbwd(m, s2, r, tt, k, lo, hi, g2, gc, gz, gm, gl, local);
    for (int j = 0; j < 12; ++j) acc[16 * th + j] = local[j];
  }
  auto g_R = at::zeros({3, 3}, means.options());
  auto g_t = at::zeros({3}, means.options());
  float* gR = g_R.data_ptr<float>();
  float* gT = g_t.data_ptr<float>();
  for (int j = 0; j < 12; ++j) {
    double sum = 0.0;
    for (int th = 0; th < nt; ++th) sum += acc[16 * th + j];
    (j < 9 ? gR[j] : gT[j - 9]) = (float)sum;
  }
  return {g_means, g_ls, g_R, g_t};
}

// ---------------------------------------------------------------- binning --------------

// Tile rectangle x0 x1 y0 y1 of a packed record (cull_pack: int bits in slots 14, 15).
static inline void rect_of(const float* g, int* rc) {
  uint32_t a, b;
  std::memcpy(&a, g + 14, 4);
  std::memcpy(&b, g + 15, 4);
  rc[0] = (int)(a & 0xffffu); rc[1] = (int)(a >> 16);
  rc[2] = (int)(b & 0xffffu); rc[3] = (int)(b >> 16);
}

// Stable LSD radix sort of (positive) float depth keys (bit patterns), 8-bit digits: for
// z > 0 the IEEE bit pattern is monotone as uint32 (replaces 3DGS's cub::DeviceRadixSort
// over [tile | depth] keys). Stable, so ties keep index order (torch.sort(stable=True)).
// Serial: ~0.3 ms at 30k, cheaper than the barriers a parallel version needs. Returns the
// buffer holding the sorted ids (ids or ids2).
static int* radix_sort_depth(uint32_t* key, int* ids, uint32_t* key2, int* ids2, size_t V) {
  for (int shift = 0; shift < 32; shift += 8) {
    size_t cnt[257] = {0};
    for (size_t j = 0; j < V; ++j) cnt[((key[j] >> shift) & 255u) + 1]++;
    bool same = false;
    for (int d = 1; d <= 256; ++d)
      if (cnt[d]) { same = cnt[d] == V; break; }
    if (same) continue;  // all keys share this digit
    for (int d = 0; d < 256; ++d) cnt[d + 1] += cnt[d];
    for (size_t j = 0; j < V; ++j) {
      size_t pos = cnt[(key[j] >> shift) & 255u]++;
      key2[pos] = key[j];
      ids2[pos] = ids[j];
    }
    std::swap(key, key2);
    std::swap(ids, ids2);
  }
  return ids;
}

// Forward rasterisation. Returns color, depth, alpha and the state the backward needs.
std::vector<at::Tensor> raster_forward(at::Tensor means2d, at::Tensor conics,
                                          at::Tensor opac, at::Tensor colors,
                                          at::Tensor depths, at::Tensor radii,
                                          at::Tensor bg, int64_t W, int64_t H,
                                          int64_t nthreads) {
  check_f32(means2d, "means2d"); check_f32(conics, "conics"); check_f32(opac, "opacities");
  check_f32(colors, "colors"); check_f32(depths, "depths"); check_f32(bg, "background");
  const int64_t N = means2d.size(0);
  const float* m2 = means2d.data_ptr<float>();
  const float* cn = conics.data_ptr<float>();
  const float* op = opac.data_ptr<float>();
  const float* cl = colors.data_ptr<float>();
  const float* dp = depths.data_ptr<float>();
  const int* rd = radii.data_ptr<int>();
  const int tiles_x = (int)((W + TILE - 1) / TILE), tiles_y = (int)((H + TILE - 1) / TILE);
  const int n_tiles = tiles_x * tiles_y;
  TORCH_CHECK(tiles_x < 65536 && tiles_y < 65536, "image of ", W, "x", H,
              " px has more than 65535 tiles along a side (tile rectangles are packed as "
              "16-bit ints)");
  const int nt = (int)std::max<int64_t>(1, nthreads);
  const bool prof = std::getenv("REEFMAP_RENDER_PROFILE") != nullptr;
  const double w_start = omp_get_wtime();
  // 1. visible Gaussians, their tile rectangles and packed records, in index order
  //    (raster_kernel cull_pack): the depth-sorted pass below then gathers one 64-byte
  //    record per Gaussian instead of reading seven arrays at random.
  std::unique_ptr<float[]> rec(new float[(size_t)std::max<int64_t>(N, 1) * PK]);
  std::unique_ptr<uint8_t[]> keep(new uint8_t[std::max<int64_t>(N, 1)]);
  std::unique_ptr<uint32_t[]> keyA(new uint32_t[N]), keyB(new uint32_t[N]);
  std::unique_ptr<int[]> idsA(new int[N]), idsB(new int[N]);
  double w_a = 0, w_b = 0;
  const Kernels kern = g_kernels;
  {
    const int ntc = threads_for(N, nt);
#pragma omp parallel num_threads(ntc)
    {
      int64_t lo, hi;
      chunk(N, omp_get_thread_num(), ntc, lo, hi);
      kern.cull(m2, cn, op, cl, dp, rd, lo, hi, tiles_x, tiles_y, rec.get(), keep.get());
    }
  }
  w_a = omp_get_wtime();
  // 2. depth order (stable: ties keep index order, as torch.sort(stable=True)).
  int V = 0;
  for (int64_t i = 0; i < N; ++i)
    if (keep[i]) {
      std::memcpy(&keyA[V], &dp[i], 4);
      idsA[V++] = (int)i;
    }
  const int* vis = radix_sort_depth(keyA.get(), idsA.get(), keyB.get(), idsB.get(), V);
  w_b = omp_get_wtime();
  auto iopt = at::TensorOptions().dtype(at::kInt);
  auto sorted_ids = at::empty({V}, iopt);
  auto packed = at::empty({V, PK}, means2d.options());
  auto goff_t = at::empty({V + 1}, iopt);
  auto toff_t = at::empty({n_tiles + 1}, iopt);
  int* sid = sorted_ids.data_ptr<int>();
  float* pk = packed.data_ptr<float>();
  int* goff = goff_t.data_ptr<int>();
  int* toff = toff_t.data_ptr<int>();
  // per-thread tile histograms of their chunk of the depth-sorted list
  std::vector<int> thist((size_t)nt * n_tiles, 0);
  std::vector<int64_t> pcnt(nt + 1, 0);
  std::unique_ptr<int[]> npair(new int[std::max(V, 1)]);
  at::Tensor tlist_t, gmaj_t;
  int* tlist = nullptr;
  int* gmaj = nullptr;
  int kmax = 0;
#pragma omp parallel num_threads(nt)
  {
    const int th = omp_get_thread_num();
    int64_t lo, hi;
    chunk(V, th, nt, lo, hi);
    int* hcount = thist.data() + (size_t)th * n_tiles;
    int64_t pairs = 0;
    for (int64_t s = lo; s < hi; ++s) {
      int i = vis[s];
      sid[s] = i;
      std::memcpy(pk + s * PK, rec.get() + (size_t)i * PK, sizeof(float) * PK);
      int rc[4];
      rect_of(pk + s * PK, rc);
      int np = (rc[1] - rc[0]) * (rc[3] - rc[2]);
      npair[s] = np;
      pairs += np;
      for (int ty = rc[2]; ty < rc[3]; ++ty)
        for (int tx = rc[0]; tx < rc[1]; ++tx) hcount[ty * tiles_x + tx]++;
    }
    pcnt[th + 1] = pairs;
#pragma omp barrier
#pragma omp single
    {
      for (int t = 0; t < nt; ++t) pcnt[t + 1] += pcnt[t];
      const int P = (int)pcnt[nt];
      tlist_t = at::empty({P}, iopt);
      gmaj_t = at::empty({P}, iopt);
      tlist = tlist_t.data_ptr<int>();
      gmaj = gmaj_t.data_ptr<int>();
      // tile offsets, and each thread's start inside each tile (thread order = depth order)
      int base = 0;
      toff[0] = 0;
      for (int j = 0; j < n_tiles; ++j) {
        int start = base;
        for (int t = 0; t < nt; ++t) {
          int c = thist[(size_t)t * n_tiles + j];
          thist[(size_t)t * n_tiles + j] = base;
          base += c;
        }
        toff[j + 1] = base;
        kmax = std::max(kmax, base - start);
      }
    }
    // goff prefix: thread-local running sum from the thread's pair base
    {
      int run = (int)pcnt[th];
      for (int64_t s = lo; s < hi; ++s) {
        goff[s] = run;
        run += npair[s];
      }
      if (th == nt - 1) goff[V] = (int)pcnt[nt];
    }
    // 3. per-tile lists in depth order, and for each (Gaussian, tile) pair its position in
    //    the tile-major list (Gaussian-major index gmaj) for the gradient reduction.
    for (int64_t s = lo; s < hi; ++s) {
      int rc[4];
      rect_of(pk + s * PK, rc);
      int q = goff[s];
      for (int ty = rc[2]; ty < rc[3]; ++ty)
        for (int tx = rc[0]; tx < rc[1]; ++tx) {
          int pos = hcount[ty * tiles_x + tx]++;
          tlist[pos] = (int)s;
          gmaj[q++] = pos;
        }
    }
  }
  const double w_binned = omp_get_wtime();
  // 4. rasterise tiles; keep each tile's 16 block lists (compacted) for the backward.
  auto opt = means2d.options();
  auto color = at::empty({H, W, 3}, opt);
  auto depth = at::empty({H, W}, opt);
  auto alpha = at::empty({H, W}, opt);
  auto tfin = at::empty({H, W}, opt);
  auto last = at::empty({H, W}, iopt);
  // Block lists of all tiles, bump-allocated (atomic cursor) in one buffer of BLK_CAP ints
  // per (Gaussian, tile) pair (typically ~3.5 are used). A tile that does not fit goes to
  // its thread's overflow buffer and everything is moved into an exact buffer afterwards
  // (rare). boff[17 j + b]: start of tile j's block b list, boff[17 j + 16]: its end.
  const int64_t cap = BLK_CAP * (int64_t)toff[n_tiles] + 16;
  auto boff_t = at::empty({17 * (int64_t)n_tiles}, iopt);
  auto blk_t = at::empty({cap}, iopt);
  float* pc = color.data_ptr<float>();
  float* pd = depth.data_ptr<float>();
  float* pa = alpha.data_ptr<float>();
  float* pt = tfin.data_ptr<float>();
  int* pl = last.data_ptr<int>();
  int* boff = boff_t.data_ptr<int>();
  int* blk = blk_t.data_ptr<int>();
  const float* bgp = bg.data_ptr<float>();
  int64_t cursor = 0;
  std::vector<std::vector<int>> ovf(nt);        // per thread: spilled tiles' lists
  std::vector<std::pair<int, int64_t>> spill_at(n_tiles, {-1, 0});  // (thread, offset)
#pragma omp parallel num_threads(nt)
  {
    const int th = omp_get_thread_num();
    // build_block_lists scratch: lists [16][K] + 16 padding; counts [16] + K + 16 scratch
    std::vector<int> blist(16 * (size_t)std::max(kmax, 1) + 16), bcount(16 + std::max(kmax, 1) + 16);
    std::vector<float> lpk((size_t)std::max(kmax, 1) * PK);
#pragma omp for schedule(dynamic, 1)
    for (int j = 0; j < n_tiles; ++j) {
      const int K = toff[j + 1] - toff[j];
      kern.fwd(pk, tlist + toff[j], K, (j % tiles_x) * TILE,
               (j / tiles_x) * TILE, (int)W, (int)H, bgp, pc, pd, pa, pt, pl, blist.data(),
               bcount.data(), lpk.data());
      int tot = 0;
      for (int b = 0; b < 16; ++b) tot += bcount[b];
      int64_t at;
#pragma omp atomic capture
      { at = cursor; cursor += tot; }
      int* dst;
      if (at + tot <= cap) {
        dst = blk + at;
      } else {
        spill_at[j] = {th, (int64_t)ovf[th].size()};
        ovf[th].resize(ovf[th].size() + tot);
        dst = ovf[th].data() + spill_at[j].second;
      }
      int* bo = boff + 17 * j;
      for (int b = 0; b < 16; ++b) {
        bo[b] = (int)at;
        std::memcpy(dst, blist.data() + (size_t)b * K, sizeof(int) * bcount[b]);
        dst += bcount[b];
        at += bcount[b];
      }
      bo[16] = (int)at;
    }
  }
  if (cursor > cap) {  // overflow: one exact buffer, same offsets
    auto big = at::empty({cursor}, iopt);
    int* pb = big.data_ptr<int>();
    std::memcpy(pb, blk, sizeof(int) * cap);
    for (int j = 0; j < n_tiles; ++j)
      if (spill_at[j].first >= 0)
        std::memcpy(pb + boff[17 * j], ovf[spill_at[j].first].data() + spill_at[j].second,
                    sizeof(int) * (boff[17 * j + 16] - boff[17 * j]));
    blk_t = big;
  }
  if (prof)
    fprintf(stderr, "raster_forward (wall): vis %.3f sort %.3f lists %.3f binning %.3f ms, tiles %.3f ms (%d Gaussians, %d pairs, %d block pairs)\n",
            1e3 * (w_a - w_start), 1e3 * (w_b - w_a), 1e3 * (w_binned - w_b), 1e3 * (w_binned - w_start), 1e3 * (omp_get_wtime() - w_binned), V, toff[n_tiles],
            (int)cursor);
  return {color, depth, alpha, packed, sorted_ids, toff_t, tlist_t, gmaj_t, goff_t, tfin, last,
          blk_t, boff_t};
}

std::vector<at::Tensor> raster_backward(at::Tensor packed, at::Tensor sorted_ids,
                                           at::Tensor toff_t, at::Tensor tlist_t,
                                           at::Tensor gmaj_t, at::Tensor goff_t,
                                           at::Tensor tfin, at::Tensor last,
                                           at::Tensor blk_t, at::Tensor boff_t,
                                           at::Tensor bg, at::Tensor g_color,
                                           at::Tensor g_depth, at::Tensor g_alpha,
                                           int64_t N, int64_t nthreads) {
  // g_depth / g_alpha may be empty (numel 0): that output got no gradient (zero)
  check_f32(g_color, "grad color"); check_f32(g_depth, "grad depth");
  check_f32(g_alpha, "grad alpha");
  const int64_t H = tfin.size(0), W = tfin.size(1);
  const int tiles_x = (int)((W + TILE - 1) / TILE), tiles_y = (int)((H + TILE - 1) / TILE);
  const int n_tiles = tiles_x * tiles_y;
  const int nt = (int)std::max<int64_t>(1, nthreads);
  const int V = (int)sorted_ids.size(0);
  const int* toff = toff_t.data_ptr<int>();
  const int* tlist = tlist_t.data_ptr<int>();
  const int* gmaj = gmaj_t.data_ptr<int>();
  const int* goff = goff_t.data_ptr<int>();
  const int* sid = sorted_ids.data_ptr<int>();
  const int* blk = blk_t.data_ptr<int>();
  const int* boff = boff_t.data_ptr<int>();
  const float* pk = packed.data_ptr<float>();
  const int P = toff[n_tiles];
  const bool prof = std::getenv("REEFMAP_RENDER_PROFILE") != nullptr;
  const double w0 = omp_get_wtime();
  // one gradient slot per (tile, Gaussian); each tile kernel zeroes its own slots
  std::unique_ptr<float[]> slots_v(new float[(size_t)std::max(P, 1) * NG + 16]);
  float* slots = (float*)(((uintptr_t)slots_v.get() + 63) & ~(uintptr_t)63);
  const Kernels kern = g_kernels;
  const float* bgp = bg.data_ptr<float>();
  const float* gcp = g_color.data_ptr<float>();
  const float* gdp = g_depth.numel() ? g_depth.data_ptr<float>() : nullptr;
  const float* gap = g_alpha.numel() ? g_alpha.data_ptr<float>() : nullptr;
  const float* ptf = tfin.data_ptr<float>();
  const int* plast = last.data_ptr<int>();
  auto opt = packed.options();
  auto g_m2 = at::empty({N, 2}, opt);
  auto g_con = at::empty({N, 3}, opt);
  auto g_op = at::empty({N}, opt);
  auto g_col = at::empty({N, 3}, opt);
  auto g_z = at::empty({N}, opt);
  float* a2 = g_m2.data_ptr<float>();
  float* ac = g_con.data_ptr<float>();
  float* ao = g_op.data_ptr<float>();
  float* acl = g_col.data_ptr<float>();
  float* az = g_z.data_ptr<float>();
  double w1 = 0;
  int kmax = 0;
  for (int j = 0; j < n_tiles; ++j) kmax = std::max(kmax, toff[j + 1] - toff[j]);
#pragma omp parallel num_threads(nt)
  {
    std::vector<float> lpk((size_t)std::max(kmax, 1) * PK);
#pragma omp for schedule(static) nowait
    for (int64_t i = 0; i < N; ++i) {
      a2[2 * i] = 0.f; a2[2 * i + 1] = 0.f;
      ac[3 * i] = 0.f; ac[3 * i + 1] = 0.f; ac[3 * i + 2] = 0.f;
      ao[i] = 0.f; acl[3 * i] = 0.f; acl[3 * i + 1] = 0.f; acl[3 * i + 2] = 0.f; az[i] = 0.f;
    }
#pragma omp for schedule(dynamic, 1)
    for (int j = 0; j < n_tiles; ++j) {
      kern.bwd(pk, tlist + toff[j], toff[j + 1] - toff[j], (j % tiles_x) * TILE,
               (j / tiles_x) * TILE, (int)W, (int)H, bgp, gcp, gdp, gap, ptf, plast,
               slots + (size_t)toff[j] * NG, blk, boff + 17 * j, lpk.data());
    }  // implicit barrier (also orders the zeroing before the scatter below)
#pragma omp master
    w1 = omp_get_wtime();
#pragma omp for schedule(static)
    for (int s = 0; s < V; ++s) {
      float acc[NG] = {0};
      for (int q = goff[s]; q < goff[s + 1]; ++q) {
        const float* sl = slots + (size_t)gmaj[q] * NG;
        for (int j = 0; j < NG; ++j) acc[j] += sl[j];
      }
      int i = sid[s];
      a2[2 * i] = acc[0]; a2[2 * i + 1] = acc[1];
      // the kernel leaves out the exact power-of-two factors of the conic gradients
      ac[3 * i] = -0.5f * acc[2]; ac[3 * i + 1] = -acc[3]; ac[3 * i + 2] = -0.5f * acc[4];
      ao[i] = acc[5];
      acl[3 * i] = acc[6]; acl[3 * i + 1] = acc[7]; acl[3 * i + 2] = acc[8];
      az[i] = acc[9];
    }
  }
  if (prof)
    fprintf(stderr, "raster_backward (wall): tiles %.3f ms, reduce %.3f ms\n",
            1e3 * (w1 - w0), 1e3 * (omp_get_wtime() - w1));
  return {g_m2, g_con, g_op, g_col, g_z};
}

// ssim_cpu.cpp
double ssim_mean(const float* x, const float* y, int H, int W, const float* g, int K, float* mom, int nt);
void ssim_grad(const float* x, const float* y, int H, int W, const float* g, int K, const float* mom,
               float grad_out, float* dx, int nt);

static void check_ssim(const at::Tensor& x, const at::Tensor& y, const at::Tensor& g) {
  check_f32(x, "ssim x");
  check_f32(y, "ssim y");
  check_f32(g, "ssim window");
  TORCH_CHECK(x.dim() == 3 && x.size(2) == 3 && x.sizes() == y.sizes(), "ssim: x, y must be [H, W, 3] alike");
  TORCH_CHECK(x.size(0) >= g.size(0) && x.size(1) >= g.size(0), "ssim: image smaller than the window");
}

// (mean SSIM [], the local moments [(H - K + 1) (W - K + 1) 15] for ssim_backward)
std::vector<at::Tensor> ssim_forward(at::Tensor x, at::Tensor y, at::Tensor g, int64_t nthreads) {
  check_ssim(x, y, g);
  const int K = (int)g.size(0);
  auto mom = at::empty({(x.size(0) - K + 1) * (x.size(1) - K + 1) * 15}, x.options());
  const double s = ssim_mean(x.data_ptr<float>(), y.data_ptr<float>(), (int)x.size(0), (int)x.size(1),
                             g.data_ptr<float>(), K, mom.data_ptr<float>(), (int)std::max<int64_t>(1, nthreads));
  return {at::full({}, s, x.options()), mom};
}

at::Tensor ssim_backward(at::Tensor x, at::Tensor y, at::Tensor g, at::Tensor mom,
                            double grad_out, int64_t nthreads) {
  check_ssim(x, y, g);
  check_f32(mom, "ssim moments");
  const int K = (int)g.size(0);
  TORCH_CHECK(mom.numel() == (x.size(0) - K + 1) * (x.size(1) - K + 1) * 15, "ssim: moments of another image");
  auto dx = at::empty_like(x);
  ssim_grad(x.data_ptr<float>(), y.data_ptr<float>(), (int)x.size(0), (int)x.size(1), g.data_ptr<float>(), K,
            mom.data_ptr<float>(), (float)grad_out, dx.data_ptr<float>(), (int)std::max<int64_t>(1, nthreads));
  return dx;
}

// cull_cpu.cpp
void cone_keep(const float* means, const float* log_scales, int64_t n, const float* c, const float* axis,
               float k_sigma, float sqrt_lowpass, float f, float max_step_m, float cos_lim, float sin_lim,
               uint8_t* keep, int nt);

// indices [M] int64 of the Gaussians inside the view cone (stages.splat.track.local_map)
at::Tensor cone_cull(at::Tensor means, at::Tensor log_scales, std::vector<double> c,
                        std::vector<double> axis, double k_sigma, double sqrt_lowpass, double f,
                        double max_step_m, double cos_lim, double sin_lim, int64_t nthreads) {
  check_f32(means, "means");
  check_f32(log_scales, "log_scales");
  const int64_t n = means.size(0);
  TORCH_CHECK(means.dim() == 2 && means.size(1) == 3 && log_scales.numel() == n, "cone_cull: [N, 3] and [N, 1]");
  const float cf[3] = {(float)c[0], (float)c[1], (float)c[2]};
  const float af[3] = {(float)axis[0], (float)axis[1], (float)axis[2]};
  auto keep = at::empty({n}, at::kByte);
  cone_keep(means.data_ptr<float>(), log_scales.data_ptr<float>(), n, cf, af, (float)k_sigma,
            (float)sqrt_lowpass, (float)f, (float)max_step_m, (float)cos_lim, (float)sin_lim,
            keep.data_ptr<uint8_t>(), (int)std::max<int64_t>(1, nthreads));
  return at::nonzero(keep).reshape({-1});
}

// Registered as operators of the namespace named by the build (torch.ops.<name>.<op>; the
// schema is inferred from the C++ signatures).
TORCH_LIBRARY(TORCH_EXTENSION_NAME, m) {
  m.def("cone_cull", &cone_cull);  // indices of the Gaussians in a view cone (cull_cpu.cpp)
  m.def("ssim_forward", &ssim_forward);  // mean SSIM of two [H, W, 3] float32 images (ssim_cpu.cpp)
  m.def("ssim_backward", &ssim_backward);  // its gradient in the first image
  m.def("project_forward", &project_forward);
  m.def("project_backward", &project_backward);
  m.def("raster_forward", &raster_forward);
  m.def("raster_backward", &raster_backward);
  m.def("set_isa", &set_isa);  // choose kernels: auto | avx512 | avx2 | generic; returns the pick
  m.def("get_isa", &get_isa);
  m.def("tune_malloc", &tune_malloc);  // raise glibc's mmap / trim thresholds (bytes)
}
