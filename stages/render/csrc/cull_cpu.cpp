// The view-cone cull of stages.splat.track.local_map on CPU, one pass over the Gaussians
// instead of a dozen torch passes (a mapping step culls the whole site's map every time).
#include <omp.h>

#include <cmath>
#include <cstdint>

// keep[i] = 1 when r >= d or cos a >= cos_lim cos b - sin_lim sin b - 1e-5 (local_map's docstring
// derives it); float32 throughout, as the torch expressions there.
void cone_keep(const float* means, const float* log_scales, int64_t n, const float* c, const float* axis,
               float k_sigma, float sqrt_lowpass, float f, float max_step_m, float cos_lim, float sin_lim,
               uint8_t* keep, int nt) {
#pragma omp parallel for num_threads(nt) schedule(static)
  for (int64_t i = 0; i < n; ++i) {
    const float vx = means[3 * i] - c[0], vy = means[3 * i + 1] - c[1], vz = means[3 * i + 2] - c[2];
    float d = std::sqrt(vx * vx + vy * vy + vz * vz);
    d = d < 1e-9f ? 1e-9f : d;
    const float cos_a = (vx * axis[0] + vy * axis[1] + vz * axis[2]) / d;
    const float sigma = std::exp(log_scales[i]);
    const float r = k_sigma * (sigma + sqrt_lowpass * d / f) + d / f + max_step_m;
    float sin_b = r / d;
    sin_b = sin_b > 1.0f ? 1.0f : sin_b;
    float cb2 = 1.0f - sin_b * sin_b;
    const float cos_b = std::sqrt(cb2 < 0.0f ? 0.0f : cb2);
    keep[i] = (r >= d) || (cos_a >= cos_lim * cos_b - sin_lim * sin_b - 1e-5f);
  }
}
