// SSIM of two [H, W, 3] float32 images and its gradient in the first, in one pass each:
// Wang et al. 2004 ("Image quality assessment: from error visibility to structural
// similarity", Eq. 13) with pytorch-msssim's defaults (its `ssim`: a normalised 1-D Gaussian
// window applied along x then y without padding, K1 = 0.01, K2 = 0.03, data range 1), the
// mean over the valid (H - K + 1) x (W - K + 1) pixels and the 3 channels. The window comes
// from the caller, so both implementations filter with the same float32 taps.
//
// The five local moments (mu_x, mu_y, E[x^2], E[y^2], E[xy]) of the 3 channels are filtered
// together as 15 interleaved channels; the backward takes them from the forward and applies the
// transposed window (a valid correlation's adjoint) to the 3 moment gradients that reach x:
//   dL/dx = W^T g_mx + 2 x W^T g_exx + y W^T g_exy.
// Rows are split over OpenMP threads; the loss sums per row in double and then over rows
// in row order, so the result does not depend on the thread count.
#include <omp.h>

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <vector>

namespace {

constexpr int NM = 15;  // 5 moments x 3 channels, interleaved: moment-major, channel-minor
constexpr double C1 = 0.01 * 0.01, C2 = 0.03 * 0.03;

// Loops written flat over contiguous floats so that they vectorise; cloned for AVX2 and the
// baseline, picked at load time (GCC target_clones).
#if defined(__x86_64__) && defined(__GNUC__)
#define REEF_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define REEF_CLONES
#endif

// out[i] += g * in[i] for i < n
REEF_CLONES void axpy(float* out, const float* in, float g, int n) {
  for (int i = 0; i < n; ++i) out[i] += g * in[i];
}

// moments[hv][wv][15] of the valid region: horizontal pass into tmp[H][Wv][15], then vertical.
void moments(const float* x, const float* y, int H, int W, const float* g, int K, int nt,
             std::vector<float>& tmp, float* mom) {
  const int Wv = W - K + 1, Hv = H - K + 1;
  tmp.assign((size_t)H * Wv * NM, 0.0f);
  std::fill(mom, mom + (size_t)Hv * Wv * NM, 0.0f);
#pragma omp parallel num_threads(nt)
  {
    std::vector<float> prod((size_t)W * NM);
#pragma omp for schedule(static)
    for (int h = 0; h < H; ++h) {
      const float* xr = x + (size_t)h * W * 3;
      const float* yr = y + (size_t)h * W * 3;
      for (int w = 0; w < W; ++w) {
        float* p = prod.data() + (size_t)w * NM;
        for (int c = 0; c < 3; ++c) {
          const float a = xr[3 * w + c], b = yr[3 * w + c];
          p[c] = a;
          p[3 + c] = b;
          p[6 + c] = a * a;
          p[9 + c] = b * b;
          p[12 + c] = a * b;
        }
      }
      float* tr = tmp.data() + (size_t)h * Wv * NM;
      for (int k = 0; k < K; ++k) axpy(tr, prod.data() + (size_t)k * NM, g[k], Wv * NM);
    }
  }
#pragma omp parallel for num_threads(nt) schedule(static)
  for (int h = 0; h < Hv; ++h) {
    float* mr = mom + (size_t)h * Wv * NM;
    for (int k = 0; k < K; ++k) axpy(mr, tmp.data() + (size_t)(h + k) * Wv * NM, g[k], Wv * NM);
  }
}

}  // namespace

// mean SSIM; x, y: [H, W, 3] contiguous; g: [K] window; H, W >= K. Writes the moments to
// mom [(H - K + 1) (W - K + 1) 15] for the backward.
double ssim_mean(const float* x, const float* y, int H, int W, const float* g, int K, float* mom, int nt) {
  std::vector<float> tmp;
  moments(x, y, H, W, g, K, nt, tmp, mom);
  const int Wv = W - K + 1, Hv = H - K + 1;
  std::vector<double> rows(Hv, 0.0);
#pragma omp parallel for num_threads(nt) schedule(static)
  for (int h = 0; h < Hv; ++h) {
    double s = 0.0;
    const float* mr = mom + (size_t)h * Wv * NM;
    for (int w = 0; w < Wv; ++w) {
      const float* m = mr + (size_t)w * NM;
      for (int c = 0; c < 3; ++c) {
        const float mx = m[c], my = m[3 + c];
        const float sxx = m[6 + c] - mx * mx, syy = m[9 + c] - my * my, sxy = m[12 + c] - mx * my;
        const float a = (2.0f * mx * my + (float)C1) / (mx * mx + my * my + (float)C1);
        const float b = (2.0f * sxy + (float)C2) / (sxx + syy + (float)C2);
        s += (double)(a * b);
      }
    }
    rows[h] = s;
  }
  double total = 0.0;
  for (int h = 0; h < Hv; ++h) total += rows[h];
  return total / (3.0 * Hv * Wv);
}

// dx [H, W, 3] = d(grad_out * mean SSIM) / dx, from the forward's moments.
void ssim_grad(const float* x, const float* y, int H, int W, const float* g, int K, const float* mom,
               float grad_out, float* dx, int nt) {
  const int Wv = W - K + 1, Hv = H - K + 1;
  const float scale = grad_out / (float)(3.0 * Hv * Wv);
  // per valid pixel and channel: the gradients of the loss in mu_x, E[x^2], E[xy]
  std::vector<float> gm((size_t)Hv * Wv * 9);
#pragma omp parallel for num_threads(nt) schedule(static)
  for (int h = 0; h < Hv; ++h) {
    for (int w = 0; w < Wv; ++w) {
      const float* m = mom + ((size_t)h * Wv + w) * NM;
      float* o = gm.data() + ((size_t)h * Wv + w) * 9;
      for (int c = 0; c < 3; ++c) {
        const float mx = m[c], my = m[3 + c];
        const float sxx = m[6 + c] - mx * mx, syy = m[9 + c] - my * my, sxy = m[12 + c] - mx * my;
        const float a1 = 2.0f * mx * my + (float)C1, a2 = mx * mx + my * my + (float)C1;
        const float b1 = 2.0f * sxy + (float)C2, b2 = sxx + syy + (float)C2;
        // S = (a1 / a2) (b1 / b2)
        const float dA1 = b1 / (a2 * b2), dA2 = -a1 * b1 / (a2 * a2 * b2);
        const float dB1 = a1 / (a2 * b2), dB2 = -a1 * b1 / (a2 * b2 * b2);
        // a1: 2 mx my, a2: mx^2, b1: 2 (exy - mx my), b2: (exx - mx^2) + ...
        const float d_mx = dA1 * 2.0f * my + dA2 * 2.0f * mx - dB1 * 2.0f * my - dB2 * 2.0f * mx;
        o[c] = scale * d_mx;
        o[3 + c] = scale * dB2;          // d S / d E[x^2]
        o[6 + c] = scale * 2.0f * dB1;   // d S / d E[xy]
      }
    }
  }
  // transposed vertical pass: t2[h] = sum_k g[k] gm[h - k], t2 [H][Wv][9]
  std::vector<float> t2((size_t)H * Wv * 9, 0.0f);
#pragma omp parallel for num_threads(nt) schedule(static)
  for (int h = 0; h < H; ++h) {
    float* tr = t2.data() + (size_t)h * Wv * 9;
    for (int k = 0; k < K; ++k) {
      const int hv = h - k;
      if (hv >= 0 && hv < Hv) axpy(tr, gm.data() + (size_t)hv * Wv * 9, g[k], Wv * 9);
    }
  }
  // transposed horizontal pass (row[w] = sum_k g[k] t2[w - k]) and the chain rule through x, x^2, xy
#pragma omp parallel num_threads(nt)
  {
    std::vector<float> row((size_t)W * 9);
#pragma omp for schedule(static)
    for (int h = 0; h < H; ++h) {
      std::fill(row.begin(), row.end(), 0.0f);
      const float* tr = t2.data() + (size_t)h * Wv * 9;
      for (int k = 0; k < K; ++k) axpy(row.data() + (size_t)k * 9, tr, g[k], Wv * 9);
      const float* xp = x + (size_t)h * W * 3;
      const float* yp = y + (size_t)h * W * 3;
      float* d = dx + (size_t)h * W * 3;
      for (int w = 0; w < W; ++w)
        for (int c = 0; c < 3; ++c) {
          const float* a = row.data() + (size_t)w * 9;
          d[3 * w + c] = a[c] + 2.0f * xp[3 * w + c] * a[3 + c] + yp[3 * w + c] * a[6 + c];
        }
    }
  }
}

