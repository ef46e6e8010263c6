// Native CPU compositing of projected 3D Gaussians: tile binning, per-tile depth sort, front-to-back
// blending and its hand-written backward, parallel over tiles with OpenMP.
//
// Semantics are gsplat 1.5.3's classic kernel: alpha = min(0.999, o * exp(-sigma)) at pixel centres (+0.5),
// fragments with sigma < 0 or alpha < 1/255 skipped, a pixel stops at the first fragment whose
// T * (1 - alpha) would be <= 1e-4 (that fragment is not blended). Inside a tile the loop runs Gaussian by
// Gaussian over the pixels of the Gaussian's footprint (the ellipse outside which alpha < 1/255), which gives
// every pixel exactly the same sequence of fragments as a per-pixel loop. The forward keeps, per pixel, the final
// transmittance and the number of list entries up to the last blended one; the backward walks each tile's
// list back to front, recovering T by division, sums each Gaussian's gradient over the tile's pixels and adds
// it once per tile to a per-thread copy of the gradients (atomics only when those copies would be too big):
// nothing per pixel-Gaussian pair is ever stored.

#include <torch/extension.h>

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

constexpr int kTile = 16;
constexpr int kTilePixels = kTile * kTile;
constexpr double kAlphaThreshold = 1.0 / 255.0;
constexpr double kMaxAlpha = 0.999;
constexpr double kMinTransmittance = 1e-4;

// exp for float that the compiler can vectorise (glibc's expf is a scalar call): e^x = 2^n · e^r with
// |r| ≤ ln2/2, Cephes' degree-6 polynomial for e^r; relative error about 2e-7 for x in [-87, 88].
inline float exp_simd(float x) {
    x = std::min(std::max(x, -87.0f), 88.0f);
    const float shifter = 12582912.0f;  // 1.5 · 2^23: adding it rounds to the nearest integer
    const float n = (x * 1.44269504088896341f + shifter) - shifter;
    const float r = (x - n * 0.693359375f) - n * -2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    const int32_t bits = (int32_t(n) + 127) << 23;
    float scale;
    std::memcpy(&scale, &bits, sizeof(scale));
    return p * scale;
}
inline double exp_simd(double x) { return std::exp(x); }

// sigma and exp(-sigma) for the pixels [x_begin, x_end) of row y (at most one tile wide), in one SIMD pass.
template <typename scalar_t>
inline void row_falloff(scalar_t mx, scalar_t my, scalar_t ca, scalar_t cb, scalar_t cc, int64_t y, int64_t x_begin,
                        int64_t x_end, scalar_t* sigma, scalar_t* vis) {
    const scalar_t dy = my - (scalar_t(y) + scalar_t(0.5));
    const int32_t count = int32_t(x_end - x_begin), first = int32_t(x_begin);
#pragma omp simd
    for (int32_t j = 0; j < count; ++j) {
        const scalar_t dx = mx - (scalar_t(first + j) + scalar_t(0.5));
        const scalar_t s = scalar_t(0.5) * (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
        sigma[j] = s;
        vis[j] = exp_simd(-s);
    }
}

// Tile lists are in depth order, so each Gaussian's data is a cache miss: fetch a few entries ahead.
constexpr int64_t kPrefetchAhead = 4;

template <typename scalar_t>
inline void prefetch_gaussian(const scalar_t* mean, const scalar_t* conic, const scalar_t* opac, const scalar_t* value,
                              int64_t i, int64_t D) {
    __builtin_prefetch(mean + 2 * i);
    __builtin_prefetch(conic + 3 * i);
    __builtin_prefetch(opac + i);
    for (int64_t d = 0; d < D; d += 64 / int64_t(sizeof(scalar_t))) __builtin_prefetch(value + i * D + d);
}

template <typename scalar_t>
inline void prefetch_for_write(scalar_t* mean, scalar_t* conic, scalar_t* opac, scalar_t* value, int64_t i, int64_t D) {
    __builtin_prefetch(mean + 2 * i, 1);
    __builtin_prefetch(conic + 3 * i, 1);
    __builtin_prefetch(opac + i, 1);
    for (int64_t d = 0; d < D; d += 64 / int64_t(sizeof(scalar_t))) __builtin_prefetch(value + i * D + d, 1);
}

struct Grid {
    int64_t width, height, tiles_x, tiles_y;
    int64_t n_tiles() const { return tiles_x * tiles_y; }
};

Grid make_grid(int64_t width, int64_t height) {
    return Grid{width, height, (width + kTile - 1) / kTile, (height + kTile - 1) / kTile};
}

// gsplat's isect_tiles box: [floor(c - r), ceil(c + r)) in tile units, clamped to the grid.
inline void tile_box(double mx, double my, int32_t rx, int32_t ry, const Grid& grid, int64_t box[4]) {
    const double cx = mx / kTile, cy = my / kTile, hx = double(rx) / kTile, hy = double(ry) / kTile;
    auto clampd = [](double v, int64_t hi) { return int64_t(std::min(std::max(v, 0.0), double(hi))); };
    box[0] = clampd(std::floor(cx - hx), grid.tiles_x);
    box[1] = clampd(std::ceil(cx + hx), grid.tiles_x);
    box[2] = clampd(std::floor(cy - hy), grid.tiles_y);
    box[3] = clampd(std::ceil(cy + hy), grid.tiles_y);
}

// The pixels of tile [x0, x1) × [y0, y1) where a Gaussian can reach alpha >= 1/255, row by row: the
// ellipse sigma <= ln(255 o) (slightly enlarged against rounding), so that alpha is only evaluated where it
// can matter. Pixels outside it have alpha < 1/255 and are skipped by every backend, so this is exact.
struct Footprint {
    int64_t y_begin, y_end;
    int32_t row_begin[kTile], row_end[kTile];  // columns [row_begin, row_end) of row y_begin + r, absolute

    Footprint(double mx, double my, double a, double b, double c, double opacity, int64_t x0, int64_t x1, int64_t y0,
              int64_t y1) {
        y_begin = y0, y_end = y1;
        if (!(opacity > 0)) {  // alpha is 0 everywhere
            y_end = y_begin;
            return;
        }
        const double sigma_cut = std::log(255.0 * opacity) + 1e-2;
        if (sigma_cut < 0) {  // alpha < 1/255 everywhere
            y_end = y_begin;
            return;
        }
        const double det = a * c - b * b;
        if (!(a > 0 && det > 0 && std::isfinite(det))) {  // not positive definite: visit the tile, alpha decides
            for (int64_t r = 0; r < y1 - y0; ++r) row_begin[r] = int32_t(x0), row_end[r] = int32_t(x1);
            return;
        }
        const double half = std::sqrt(2.0 * sigma_cut * a / det) + 1e-3;  // vertical half-extent of the ellipse
        y_begin = clamp_index(std::ceil(my - half - 0.5), y0, y1);
        y_end = clamp_index(std::floor(my + half - 0.5) + 1.0, y0, y1);
        const double inv_a = 1.0 / a, two_cut = 2.0 * sigma_cut;
        const int32_t rows = int32_t(y_end - y_begin), first = int32_t(y_begin);
        double lo[kTile], hi[kTile];
#pragma omp simd
        for (int32_t r = 0; r < rows; ++r) {
            const double v = (double(first + r) + 0.5) - my;
            const double disc = std::max(b * b * v * v - a * (c * v * v - two_cut), 0.0);
            const double root = std::sqrt(disc);
            lo[r] = mx + (-b * v - root) * inv_a - 0.5 - 1e-3;
            hi[r] = mx + (-b * v + root) * inv_a - 0.5 + 1e-3;
        }
        for (int32_t r = 0; r < rows; ++r) {
            row_begin[r] = int32_t(clamp_index(std::ceil(lo[r]), x0, x1));
            row_end[r] = int32_t(clamp_index(std::floor(hi[r]) + 1.0, x0, x1));
        }
    }

    static int64_t clamp_index(double v, int64_t lo, int64_t hi) {
        return int64_t(std::min(std::max(v, double(lo)), double(hi)));
    }

    void row(int64_t y, int64_t& begin, int64_t& end) const {
        begin = row_begin[y - y_begin], end = row_end[y - y_begin];
    }
};

template <typename scalar_t>
std::vector<torch::Tensor> bin_impl(const torch::Tensor& means2d, const torch::Tensor& radii, const torch::Tensor& depths,
                                    const Grid& grid) {
    const int64_t C = means2d.size(0), N = means2d.size(1), n_tiles = grid.n_tiles();
    const scalar_t* mean = means2d.data_ptr<scalar_t>();
    const scalar_t* depth = depths.data_ptr<scalar_t>();
    const int32_t* radius = radii.data_ptr<int32_t>();
    auto offsets = torch::zeros({C, n_tiles + 1}, torch::kInt64);
    int64_t* off = offsets.data_ptr<int64_t>();
    int64_t total = 0;
    std::vector<int64_t> camera_base(C + 1, 0);
    for (int64_t c = 0; c < C; ++c) {
        int64_t* counts = off + c * (n_tiles + 1) + 1;
        for (int64_t g = 0; g < N; ++g) {
            const int64_t i = c * N + g;
            if (radius[2 * i] <= 0 || radius[2 * i + 1] <= 0) continue;
            int64_t box[4];
            tile_box(mean[2 * i], mean[2 * i + 1], radius[2 * i], radius[2 * i + 1], grid, box);
            for (int64_t ty = box[2]; ty < box[3]; ++ty)
                for (int64_t tx = box[0]; tx < box[1]; ++tx) ++counts[ty * grid.tiles_x + tx];
        }
        for (int64_t t = 0; t < n_tiles; ++t) counts[t] += counts[t - 1];  // counts[-1] is the row's leading 0
        total += counts[n_tiles - 1];
        camera_base[c + 1] = total;
    }
    auto ids = torch::empty({total}, torch::kInt32);
    int32_t* id = ids.data_ptr<int32_t>();
    for (int64_t c = 0; c < C; ++c) {
        const int64_t* row = off + c * (n_tiles + 1);
        std::vector<int64_t> cursor(row, row + n_tiles);
        int32_t* out = id + camera_base[c];
        for (int64_t g = 0; g < N; ++g) {  // ascending ids, so the stable sort below breaks depth ties by id
            const int64_t i = c * N + g;
            if (radius[2 * i] <= 0 || radius[2 * i + 1] <= 0) continue;
            int64_t box[4];
            tile_box(mean[2 * i], mean[2 * i + 1], radius[2 * i], radius[2 * i + 1], grid, box);
            for (int64_t ty = box[2]; ty < box[3]; ++ty)
                for (int64_t tx = box[0]; tx < box[1]; ++tx) out[cursor[ty * grid.tiles_x + tx]++] = int32_t(g);
        }
    }
    // Offsets become absolute positions in `ids`.
    for (int64_t c = 0; c < C; ++c)
        for (int64_t t = 0; t <= n_tiles; ++t) off[c * (n_tiles + 1) + t] += camera_base[c];
#pragma omp parallel for schedule(dynamic, 4) num_threads(at::get_num_threads())
    for (int64_t job = 0; job < C * n_tiles; ++job) {
        const int64_t c = job / n_tiles, t = job % n_tiles;
        const int64_t begin = off[c * (n_tiles + 1) + t], end = off[c * (n_tiles + 1) + t + 1];
        const scalar_t* d = depth + c * N;
        std::stable_sort(id + begin, id + end, [d](int32_t a, int32_t b) { return d[a] < d[b]; });
    }
    return {offsets, ids};
}

std::vector<torch::Tensor> bin_gaussians(torch::Tensor means2d, torch::Tensor radii, torch::Tensor depths, int64_t width,
                                         int64_t height) {
    const Grid grid = make_grid(width, height);
    std::vector<torch::Tensor> result;
    AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "bin_gaussians", [&] {
        result = bin_impl<scalar_t>(means2d.contiguous(), radii.contiguous(), depths.contiguous(), grid);
    });
    return result;
}

template <typename scalar_t>
void forward_impl(const scalar_t* mean, const scalar_t* conic, const scalar_t* opac, const scalar_t* value,
                  const int64_t* off, const int32_t* id, int64_t C, int64_t N, int64_t D,
                  const Grid& grid, scalar_t* out_value, scalar_t* out_transmittance, int32_t* out_last,
                  int64_t* blended) {
    const int64_t n_tiles = grid.n_tiles();
    int64_t blended_total = 0;
#pragma omp parallel num_threads(at::get_num_threads()) reduction(+ : blended_total)
    {
        std::vector<scalar_t> T(kTilePixels), acc(kTilePixels * std::max<int64_t>(D, 1));
        std::vector<int32_t> last(kTilePixels);
        std::vector<char> done(kTilePixels);
        scalar_t sigma_row[kTile], vis_row[kTile];
#pragma omp for schedule(dynamic, 1)
        for (int64_t job = 0; job < C * n_tiles; ++job) {
            const int64_t c = job / n_tiles, t = job % n_tiles;
            const int64_t x0 = (t % grid.tiles_x) * kTile, y0 = (t / grid.tiles_x) * kTile;
            const int64_t x1 = std::min(x0 + kTile, grid.width), y1 = std::min(y0 + kTile, grid.height);
            const int64_t begin = off[c * (n_tiles + 1) + t], end = off[c * (n_tiles + 1) + t + 1];
            std::fill(T.begin(), T.end(), scalar_t(1));
            std::fill(acc.begin(), acc.end(), scalar_t(0));
            std::fill(last.begin(), last.end(), 0);
            std::fill(done.begin(), done.end(), 0);
            const int64_t active = (x1 - x0) * (y1 - y0);
            int64_t n_done = 0;
            for (int64_t k = begin; k < end && n_done < active; ++k) {
                if (k + kPrefetchAhead < end) prefetch_gaussian(mean, conic, opac, value, c * N + id[k + kPrefetchAhead], D);
                const int64_t i = c * N + id[k];
                const scalar_t mx = mean[2 * i], my = mean[2 * i + 1];
                const scalar_t ca = conic[3 * i], cb = conic[3 * i + 1], cc = conic[3 * i + 2];
                const scalar_t o = opac[i];
                const scalar_t* v = value + i * D;
                const Footprint foot(mx, my, ca, cb, cc, o, x0, x1, y0, y1);
                for (int64_t y = foot.y_begin; y < foot.y_end; ++y) {
                    int64_t x_begin, x_end;
                    foot.row(y, x_begin, x_end);
                    if (x_begin >= x_end) continue;
                    row_falloff(mx, my, ca, cb, cc, y, x_begin, x_end, sigma_row, vis_row);
                    for (int64_t x = x_begin; x < x_end; ++x) {
                        const int64_t p = (y - y0) * kTile + (x - x0);
                        if (done[p]) continue;
                        const scalar_t sigma = sigma_row[x - x_begin];
                        const scalar_t alpha = std::min(scalar_t(kMaxAlpha), o * vis_row[x - x_begin]);
                        if (sigma < 0 || alpha < scalar_t(kAlphaThreshold)) continue;
                        const scalar_t next_T = T[p] * (scalar_t(1) - alpha);
                        if (next_T <= scalar_t(kMinTransmittance)) {
                            done[p] = 1;
                            ++n_done;
                            continue;
                        }
                        const scalar_t w = alpha * T[p];
                        scalar_t* a = acc.data() + p * D;
#pragma omp simd
                        for (int64_t d = 0; d < D; ++d) a[d] += w * v[d];
                        T[p] = next_T;
                        last[p] = int32_t(k - begin + 1);
                        ++blended_total;
                    }
                }
            }
            for (int64_t y = y0; y < y1; ++y)
                for (int64_t x = x0; x < x1; ++x) {
                    const int64_t p = (y - y0) * kTile + (x - x0);
                    const int64_t pix = (c * grid.height + y) * grid.width + x;
                    out_transmittance[pix] = T[p];
                    out_last[pix] = last[p];
                    for (int64_t d = 0; d < D; ++d) out_value[pix * D + d] = acc[p * D + d];
                }
        }
    }
    *blended = blended_total;
}

// Returns (values (C,H,W,D), transmittance (C,H,W), last (C,H,W) int32, blended pairs (int64 scalar)).
std::vector<torch::Tensor> composite_forward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opacities,
                                             torch::Tensor values, torch::Tensor offsets, torch::Tensor ids,
                                             int64_t width, int64_t height) {
    const Grid grid = make_grid(width, height);
    const int64_t C = means2d.size(0), N = means2d.size(1), D = values.size(2);
    means2d = means2d.contiguous(), conics = conics.contiguous(), opacities = opacities.contiguous();
    values = values.contiguous();
    auto options = means2d.options();
    auto out_value = torch::empty({C, height, width, D}, options);
    auto out_transmittance = torch::empty({C, height, width}, options);
    auto out_last = torch::empty({C, height, width}, torch::kInt32);
    auto blended = torch::zeros({}, torch::kInt64);
    AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "composite_forward", [&] {
        forward_impl<scalar_t>(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(), opacities.data_ptr<scalar_t>(),
                               values.data_ptr<scalar_t>(), offsets.data_ptr<int64_t>(), ids.data_ptr<int32_t>(),
                               C, N, D, grid, out_value.data_ptr<scalar_t>(),
                               out_transmittance.data_ptr<scalar_t>(), out_last.data_ptr<int32_t>(),
                               blended.data_ptr<int64_t>());
    });
    return {out_value, out_transmittance, out_last, blended};
}

// Gradient sums of one thread: straight into the outputs (thread 0, or the only thread), into a private
// copy that is added to the outputs at the end, or, when private copies would be too big, with atomics.
template <typename scalar_t>
struct GradientSink {
    scalar_t *mean, *conic, *opac, *value;
    bool atomic;

    void add(scalar_t* target, scalar_t v) const {
        if (atomic) {
#pragma omp atomic
            *target += v;
        } else {
            *target += v;
        }
    }
};

constexpr int64_t kMaxPrivateGradientBytes = int64_t(512) << 20;

template <typename scalar_t>
void backward_impl(const scalar_t* mean, const scalar_t* conic, const scalar_t* opac, const scalar_t* value,
                   const int64_t* off, const int32_t* id, const scalar_t* transmittance,
                   const int32_t* last_in, const scalar_t* grad_value, const scalar_t* grad_alpha, int64_t C, int64_t N,
                   int64_t D, const Grid& grid, scalar_t* g_mean, scalar_t* g_conic, scalar_t* g_opac,
                   scalar_t* g_value) {
    const int64_t n_tiles = grid.n_tiles();
    const int threads = std::max(1, at::get_num_threads());
    const int64_t per_copy = C * N * (6 + D);
    const bool private_copies =
        threads > 1 && int64_t(threads - 1) * per_copy * int64_t(sizeof(scalar_t)) <= kMaxPrivateGradientBytes;
    std::vector<std::vector<scalar_t>> copies(private_copies ? threads - 1 : 0);
#pragma omp parallel num_threads(threads)
    {
        const int thread = omp_get_thread_num();
        GradientSink<scalar_t> sink{g_mean, g_conic, g_opac, g_value, threads > 1 && !private_copies};
        if (private_copies && thread > 0) {
            std::vector<scalar_t>& copy = copies[thread - 1];
            copy.assign(per_copy, scalar_t(0));
            sink = {copy.data(), copy.data() + 2 * C * N, copy.data() + 5 * C * N, copy.data() + 6 * C * N, false};
        }
        const int64_t Dp = std::max<int64_t>(D, 1);
        std::vector<scalar_t> T(kTilePixels), S(kTilePixels * Dp), gC(kTilePixels * Dp), gAT(kTilePixels), gv(Dp);
        std::vector<int32_t> last(kTilePixels);
        scalar_t sigma_row[kTile], vis_row[kTile];
#pragma omp for schedule(dynamic, 1)
        for (int64_t job = 0; job < C * n_tiles; ++job) {
            const int64_t c = job / n_tiles, t = job % n_tiles;
            const int64_t x0 = (t % grid.tiles_x) * kTile, y0 = (t / grid.tiles_x) * kTile;
            const int64_t x1 = std::min(x0 + kTile, grid.width), y1 = std::min(y0 + kTile, grid.height);
            const int64_t begin = off[c * (n_tiles + 1) + t];
            int32_t max_last = 0;
            std::fill(last.begin(), last.end(), 0);
            std::fill(S.begin(), S.end(), scalar_t(0));
            for (int64_t y = y0; y < y1; ++y)
                for (int64_t x = x0; x < x1; ++x) {
                    const int64_t p = (y - y0) * kTile + (x - x0);
                    const int64_t pix = (c * grid.height + y) * grid.width + x;
                    T[p] = transmittance[pix];
                    gAT[p] = grad_alpha[pix] * transmittance[pix];  // d(1 - T_final)/d alpha_i = T_final / (1 - alpha_i)
                    last[p] = last_in[pix];
                    max_last = std::max(max_last, last[p]);
                    for (int64_t d = 0; d < D; ++d) gC[p * D + d] = grad_value[pix * D + d];
                }
            for (int64_t kk = int64_t(max_last) - 1; kk >= 0; --kk) {
                if (kk >= kPrefetchAhead) {
                    const int64_t ahead = c * N + id[begin + kk - kPrefetchAhead];
                    prefetch_gaussian(mean, conic, opac, value, ahead, D);
                    prefetch_for_write(sink.mean, sink.conic, sink.opac, sink.value, ahead, D);
                }
                const int64_t g = id[begin + kk];
                const int64_t i = c * N + g;
                const scalar_t mx = mean[2 * i], my = mean[2 * i + 1];
                const scalar_t ca = conic[3 * i], cb = conic[3 * i + 1], cc = conic[3 * i + 2];
                const scalar_t o = opac[i];
                const scalar_t* v = value + i * D;
                const Footprint foot(mx, my, ca, cb, cc, o, x0, x1, y0, y1);
                scalar_t gmx = 0, gmy = 0, ga = 0, gb = 0, gc = 0, go = 0;
                std::fill(gv.begin(), gv.end(), scalar_t(0));
                bool touched = false;
                for (int64_t y = foot.y_begin; y < foot.y_end; ++y) {
                    const scalar_t dy = my - (scalar_t(y) + scalar_t(0.5));
                    int64_t x_begin, x_end;
                    foot.row(y, x_begin, x_end);
                    if (x_begin >= x_end) continue;
                    row_falloff(mx, my, ca, cb, cc, y, x_begin, x_end, sigma_row, vis_row);
                    for (int64_t x = x_begin; x < x_end; ++x) {
                        const int64_t p = (y - y0) * kTile + (x - x0);
                        if (kk >= last[p]) continue;
                        const scalar_t dx = mx - (scalar_t(x) + scalar_t(0.5));
                        const scalar_t sigma = sigma_row[x - x_begin];
                        const scalar_t vis = vis_row[x - x_begin];
                        const scalar_t raw = o * vis;
                        const scalar_t alpha = std::min(scalar_t(kMaxAlpha), raw);
                        if (sigma < 0 || alpha < scalar_t(kAlphaThreshold)) continue;
                        touched = true;
                        const scalar_t ra = scalar_t(1) / (scalar_t(1) - alpha);
                        T[p] *= ra;  // transmittance in front of this fragment
                        const scalar_t w = alpha * T[p];
                        scalar_t g_alpha = gAT[p] * ra;
                        scalar_t* s = S.data() + p * D;
                        const scalar_t* gcp = gC.data() + p * D;
#pragma omp simd reduction(+ : g_alpha)
                        for (int64_t d = 0; d < D; ++d) {
                            g_alpha += gcp[d] * (T[p] * v[d] - s[d] * ra);
                            gv[d] += w * gcp[d];
                            s[d] += w * v[d];
                        }
                        if (raw <= scalar_t(kMaxAlpha)) {
                            const scalar_t g_sigma = -raw * g_alpha;
                            go += vis * g_alpha;
                            ga += scalar_t(0.5) * g_sigma * dx * dx;
                            gb += g_sigma * dx * dy;
                            gc += scalar_t(0.5) * g_sigma * dy * dy;
                            gmx += g_sigma * (ca * dx + cb * dy);
                            gmy += g_sigma * (cb * dx + cc * dy);
                        }
                    }
                }
                if (!touched) continue;
                sink.add(sink.mean + 2 * i, gmx);
                sink.add(sink.mean + 2 * i + 1, gmy);
                sink.add(sink.conic + 3 * i, ga);
                sink.add(sink.conic + 3 * i + 1, gb);
                sink.add(sink.conic + 3 * i + 2, gc);
                sink.add(sink.opac + i, go);
                for (int64_t d = 0; d < D; ++d) sink.add(sink.value + i * D + d, gv[d]);
            }
        }
    }
    const int64_t CN = C * N;
    for (const std::vector<scalar_t>& copy : copies) {
        const scalar_t* src = copy.data();
#pragma omp parallel for num_threads(threads) schedule(static)
        for (int64_t e = 0; e < per_copy; ++e) {
            if (e < 2 * CN) g_mean[e] += src[e];
            else if (e < 5 * CN) g_conic[e - 2 * CN] += src[e];
            else if (e < 6 * CN) g_opac[e - 5 * CN] += src[e];
            else g_value[e - 6 * CN] += src[e];
        }
    }
}

// Returns gradients w.r.t. (means2d, conics, opacities, values).
std::vector<torch::Tensor> composite_backward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opacities,
                                              torch::Tensor values, torch::Tensor offsets, torch::Tensor ids,
                                              torch::Tensor transmittance, torch::Tensor last,
                                              torch::Tensor grad_values, torch::Tensor grad_alpha, int64_t width,
                                              int64_t height) {
    const Grid grid = make_grid(width, height);
    const int64_t C = means2d.size(0), N = means2d.size(1), D = values.size(2);
    means2d = means2d.contiguous(), conics = conics.contiguous(), opacities = opacities.contiguous();
    values = values.contiguous(), grad_values = grad_values.contiguous();
    grad_alpha = grad_alpha.contiguous(), transmittance = transmittance.contiguous(), last = last.contiguous();
    auto g_mean = torch::zeros_like(means2d), g_conic = torch::zeros_like(conics);
    auto g_opac = torch::zeros_like(opacities), g_value = torch::zeros_like(values);
    AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "composite_backward", [&] {
        backward_impl<scalar_t>(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(), opacities.data_ptr<scalar_t>(),
                                values.data_ptr<scalar_t>(), offsets.data_ptr<int64_t>(), ids.data_ptr<int32_t>(),
                                transmittance.data_ptr<scalar_t>(), last.data_ptr<int32_t>(),
                                grad_values.data_ptr<scalar_t>(), grad_alpha.data_ptr<scalar_t>(), C, N, D, grid,
                                g_mean.data_ptr<scalar_t>(), g_conic.data_ptr<scalar_t>(), g_opac.data_ptr<scalar_t>(),
                                g_value.data_ptr<scalar_t>());
    });
    return {g_mean, g_conic, g_opac, g_value};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("bin_gaussians", &bin_gaussians, "Tile lists of Gaussians, depth-sorted per tile");
    m.def("composite_forward", &composite_forward, "Front-to-back blending per tile");
    m.def("composite_backward", &composite_backward, "Back-to-front gradient of the blending");
}
