// Native CPU compositing of projected 3D Gaussians: tile binning, per-tile depth sort, front-to-back
// blending and its hand-written backward, parallel over tiles with OpenMP.
//
// Semantics are gsplat 1.5.3's classic kernel: alpha = min(0.999, o * exp(-sigma)) at pixel centres (+0.5),
// fragments with sigma < 0 or alpha < 1/255 skipped, a pixel stops at the first fragment whose
// T * (1 - alpha) would be <= 1e-4 (that fragment is not blended). Inside a tile the loop runs Gaussian by
// Gaussian over the pixels of the Gaussian's footprint (the bounding box of the ellipse outside which
// alpha < 1/255), in branch-free SIMD chunks of 8 columns of a row, which gives every pixel exactly the same
// sequence of fragments as a per-pixel loop. The forward keeps, per pixel, the final
// transmittance and the number of list entries up to the last blended one; the backward walks each tile's
// list back to front, recovering T by division, keeps per pixel only the scalar dL/dout · (what is blended
// behind the current fragment) instead of the D channels behind it, sums each Gaussian's gradient over the
// tile's pixels and adds
// it once per tile to a per-thread copy of the gradients (atomics only when those copies would be too big):
// nothing per pixel-Gaussian pair is ever stored. The threads take tiles dynamically, so which tiles' sums meet in
// which copy, and the rounding, vary from run to run; the deterministic backward gives each thread a fixed set of
// tiles instead (balanced by the work the forward measured) and never uses atomics, so a fixed thread count gives
// bit-identical gradients.

#include <torch/extension.h>

#include <omp.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <functional>
#include <numeric>
#include <queue>
#include <utility>
#include <vector>

namespace {

constexpr int kTile = 16;
constexpr int kChunk = 8;  // columns per SIMD pass: one AVX2 vector of floats
// Tile arrays pad each row with kChunk columns (never blended), so that a chunk may start at any column.
constexpr int kRowStride = kTile + kChunk;
constexpr int kTileCells = kTile * kRowStride;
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

// sigma at the centre of pixel (x, y), given dx = mx - (x + 0.5) and dy = my - (y + 0.5).
template <typename scalar_t>
inline scalar_t falloff(scalar_t ca, scalar_t cb, scalar_t cc, scalar_t dx, scalar_t dy) {
    return scalar_t(0.5) * (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
}

// Tile lists are in depth order, so each Gaussian's data is a cache miss: fetch a few entries ahead.
constexpr int64_t kPrefetchAhead = 4;

template <typename scalar_t>
inline void prefetch_gaussian(const scalar_t* mean, const scalar_t* conic, const scalar_t* opac, const scalar_t* value,
                              const int32_t* boxes, int64_t i, int64_t D) {
    __builtin_prefetch(boxes + 4 * i);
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

// The pixel box [x_begin, x_end) × [y_begin, y_end) of each Gaussian outside which alpha < 1/255: the bounding
// box of the ellipse sigma <= ln(255 o) (slightly enlarged against rounding), four int32 per Gaussian. The
// blending kernels evaluate the box's part of a tile in SIMD chunks of kChunk columns of a row, where the alpha
// test itself skips the pixels outside the ellipse, so this is exact. It depends only on the Gaussian: computed
// once per forward (instead of once per tile) and handed to the backward.
template <typename scalar_t>
void footprint_boxes(const scalar_t* mean, const scalar_t* conic, const scalar_t* opac, int64_t count, const Grid& grid,
                     int32_t* boxes) {
    // NaN goes to 0: such a Gaussian gets an empty box.
    auto clamp = [](double v, int64_t hi) { return int32_t(v >= 0 ? (v <= double(hi) ? v : double(hi)) : 0.0); };
#pragma omp parallel for schedule(static) num_threads(at::get_num_threads())
    for (int64_t i = 0; i < count; ++i) {
        const double mx = mean[2 * i], my = mean[2 * i + 1], a = conic[3 * i], b = conic[3 * i + 1], c = conic[3 * i + 2];
        const double opacity = opac[i];
        int32_t* box = boxes + 4 * i;
        box[0] = box[1] = box[2] = box[3] = 0;  // empty: alpha < 1/255 everywhere
        const double sigma_cut = opacity > 0 ? std::log(255.0 * opacity) + 1e-2 : -1.0;
        const double det = a * c - b * b;
        if (sigma_cut >= 0 && !(a > 0 && det > 0 && std::isfinite(det))) {  // not positive definite: alpha decides
            box[1] = int32_t(grid.width), box[3] = int32_t(grid.height);
        } else if (sigma_cut >= 0) {
            // Half-extents of the ellipse: sqrt(2 cut c / det) horizontally, sqrt(2 cut a / det) vertically.
            const double hx = std::sqrt(2.0 * sigma_cut * c / det) + 1e-3;
            const double hy = std::sqrt(2.0 * sigma_cut * a / det) + 1e-3;
            box[0] = clamp(std::ceil(mx - hx - 0.5), grid.width);
            box[1] = clamp(std::floor(mx + hx - 0.5) + 1.0, grid.width);
            box[2] = clamp(std::ceil(my - hy - 0.5), grid.height);
            box[3] = clamp(std::floor(my + hy - 0.5) + 1.0, grid.height);
        }
    }
}

// The part of a footprint box inside tile [x0, x1) × [y0, y1): rows [y_begin, y_end), tile columns
// [col_begin, col_end).
inline void box_in_tile(const int32_t* box, int64_t x0, int64_t x1, int64_t y0, int64_t y1, int64_t& col_begin,
                        int64_t& col_end, int64_t& y_begin, int64_t& y_end) {
    col_begin = std::max<int64_t>(box[0], x0) - x0;
    col_end = std::min<int64_t>(box[1], x1) - x0;
    y_begin = std::max<int64_t>(box[2], y0), y_end = std::min<int64_t>(box[3], y1);
}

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
    // Tile boxes in parallel, once; the counting and filling passes below only read them. An empty box
    // (x0 == x1) marks a Gaussian that is not drawn.
    std::vector<std::array<int32_t, 4>> boxes(C * N);
#pragma omp parallel for schedule(static) num_threads(at::get_num_threads())
    for (int64_t i = 0; i < C * N; ++i) {
        int64_t box[4] = {0, 0, 0, 0};
        if (radius[2 * i] > 0 && radius[2 * i + 1] > 0)
            tile_box(mean[2 * i], mean[2 * i + 1], radius[2 * i], radius[2 * i + 1], grid, box);
        boxes[i] = {int32_t(box[0]), int32_t(box[1]), int32_t(box[2]), int32_t(box[3])};
    }
    for (int64_t c = 0; c < C; ++c) {
        int64_t* counts = off + c * (n_tiles + 1) + 1;
        for (int64_t g = 0; g < N; ++g) {
            const std::array<int32_t, 4>& box = boxes[c * N + g];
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
        for (int64_t g = 0; g < N; ++g) {
            const std::array<int32_t, 4>& box = boxes[c * N + g];
            for (int64_t ty = box[2]; ty < box[3]; ++ty)
                for (int64_t tx = box[0]; tx < box[1]; ++tx) out[cursor[ty * grid.tiles_x + tx]++] = int32_t(g);
        }
    }
    // Offsets become absolute positions in `ids`.
    for (int64_t c = 0; c < C; ++c)
        for (int64_t t = 0; t <= n_tiles; ++t) off[c * (n_tiles + 1) + t] += camera_base[c];
    // Sorting (depth, id) pairs by value, ties by id, equals a stable sort of the ascending ids by depth, and
    // keeps the depths next to the ids instead of loading them through the ids at every comparison.
    struct Key {
        scalar_t depth;
        int32_t id;
        bool operator<(const Key& other) const { return depth < other.depth || (depth == other.depth && id < other.id); }
    };
#pragma omp parallel num_threads(at::get_num_threads())
    {
        std::vector<Key> keys;
#pragma omp for schedule(dynamic, 4)
        for (int64_t job = 0; job < C * n_tiles; ++job) {
            const int64_t c = job / n_tiles, t = job % n_tiles;
            const int64_t begin = off[c * (n_tiles + 1) + t], end = off[c * (n_tiles + 1) + t + 1];
            const scalar_t* d = depth + c * N;
            keys.resize(end - begin);
            for (int64_t k = begin; k < end; ++k) keys[k - begin] = Key{d[id[k]], id[k]};
            std::sort(keys.begin(), keys.end());
            for (int64_t k = begin; k < end; ++k) id[k] = keys[k - begin].id;
        }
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
                  int32_t* boxes, int64_t* work, int64_t* blended) {
    const int64_t n_tiles = grid.n_tiles();
    footprint_boxes(mean, conic, opac, C * N, grid, boxes);
    int64_t blended_total = 0;
#pragma omp parallel num_threads(at::get_num_threads()) reduction(+ : blended_total)
    {
        // Tile state at p = row * kRowStride + column, so that a chunk is contiguous; the sums are channel-major
        // (acc[d * kTileCells + p]), so that a chunk of one channel is a SIMD vector too.
        std::vector<scalar_t> acc(kTileCells * std::max<int64_t>(D, 1));
        alignas(64) scalar_t T[kTileCells], weight[kChunk];
        alignas(64) int32_t last[kTileCells], done[kTileCells];
#pragma omp for schedule(dynamic, 1)
        for (int64_t job = 0; job < C * n_tiles; ++job) {
            const int64_t c = job / n_tiles, t = job % n_tiles;
            const int64_t x0 = (t % grid.tiles_x) * kTile, y0 = (t / grid.tiles_x) * kTile;
            const int64_t x1 = std::min(x0 + kTile, grid.width), y1 = std::min(y0 + kTile, grid.height);
            const int64_t begin = off[c * (n_tiles + 1) + t], end = off[c * (n_tiles + 1) + t + 1];
            std::fill(T, T + kTileCells, scalar_t(1));
            std::fill(acc.begin(), acc.end(), scalar_t(0));
            std::fill(last, last + kTileCells, 0);
            for (int p = 0; p < kTileCells; ++p) done[p] = x0 + p % kRowStride >= x1;  // columns past the image edge
            const int64_t active = (x1 - x0) * (y1 - y0);
            int64_t n_done = 0, chunks = 0;
            for (int64_t k = begin; k < end && n_done < active; ++k) {
                if (k + kPrefetchAhead < end)
                    prefetch_gaussian(mean, conic, opac, value, boxes, c * N + id[k + kPrefetchAhead], D);
                const int64_t i = c * N + id[k];
                const scalar_t mx = mean[2 * i], my = mean[2 * i + 1];
                const scalar_t ca = conic[3 * i], cb = conic[3 * i + 1], cc = conic[3 * i + 2];
                const scalar_t o = opac[i];
                const scalar_t* v = value + i * D;
                const int32_t entry = int32_t(k - begin + 1);
                int64_t col_begin, col_end, y_begin, y_end;
                box_in_tile(boxes + 4 * i, x0, x1, y0, y1, col_begin, col_end, y_begin, y_end);
                for (int64_t y = y_begin; y < y_end; ++y)
                    for (int64_t col = col_begin; col < col_end; col += kChunk) {
                        ++chunks;
                        const int64_t p0 = (y - y0) * kRowStride + col;
                        scalar_t* Tr = T + p0;
                        int32_t *last_r = last + p0, *done_r = done + p0;
                        const scalar_t dy = my - (scalar_t(y) + scalar_t(0.5));
                        uint32_t blend_bits = 0, stop_bits = 0;
                        // A chunk of the row at once, branch-free: a fragment with sigma < 0 or alpha < 1/255 is
                        // skipped, one that would bring T to <= 1e-4 stops its pixel without being blended.
#pragma omp simd reduction(| : blend_bits, stop_bits)
                        for (int32_t j = 0; j < kChunk; ++j) {
                            const scalar_t dx = mx - (scalar_t(int32_t(x0 + col) + j) + scalar_t(0.5));
                            const scalar_t sigma = falloff(ca, cb, cc, dx, dy);
                            const scalar_t raw = o * exp_simd(-sigma);
                            const scalar_t alpha = std::min(scalar_t(kMaxAlpha), raw);
                            // Loaded once and always stored back: GCC would make masked stores of `x = c ? y : x`,
                            // behind a branch on the mask.
                            const scalar_t T_old = Tr[j];
                            const int32_t last_old = last_r[j], done_old = done_r[j];
                            // alpha >= 1/255 exactly when raw >= 1/255; testing raw keeps GCC's vectoriser happy.
                            const bool live = (done_old == 0) & (sigma >= 0) & (raw >= scalar_t(kAlphaThreshold));
                            const scalar_t next_T = T_old * (scalar_t(1) - alpha);
                            const bool stop = live & (next_T <= scalar_t(kMinTransmittance));
                            const bool blend = live & !stop;
                            weight[j] = blend ? alpha * T_old : scalar_t(0);
                            Tr[j] = blend ? next_T : T_old;
                            last_r[j] = blend ? entry : last_old;
                            done_r[j] = done_old | int32_t(stop);
                            blend_bits |= uint32_t(blend) << j;
                            stop_bits |= uint32_t(stop) << j;
                        }
                        n_done += __builtin_popcount(stop_bits);
                        if (blend_bits == 0) continue;
                        blended_total += __builtin_popcount(blend_bits);
                        for (int64_t d = 0; d < D; ++d) {
                            const scalar_t vd = v[d];
                            scalar_t* a = acc.data() + d * kTileCells + p0;
                            // Blended fragments have weight > 0; selecting keeps an infinite value out of the others.
#pragma omp simd
                            for (int32_t j = 0; j < kChunk; ++j) a[j] += weight[j] != 0 ? weight[j] * vd : scalar_t(0);
                        }
                    }
            }
            for (int64_t y = y0; y < y1; ++y)
                for (int64_t x = x0; x < x1; ++x) {
                    const int64_t p = (y - y0) * kRowStride + (x - x0);
                    const int64_t pix = (c * grid.height + y) * grid.width + x;
                    out_transmittance[pix] = T[p];
                    out_last[pix] = last[p];
                    for (int64_t d = 0; d < D; ++d) out_value[pix * D + d] = acc[d * kTileCells + p];
                }
            work[job] = chunks;
        }
    }
    *blended = blended_total;
}

// Returns (values (C,H,W,D), transmittance (C,H,W), last (C,H,W) int32, blended pairs (int64 scalar), and for the
// backward the footprint boxes (C,N,4) int32 and the SIMD chunks evaluated per tile (C,n_tiles) int64.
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
    auto boxes = torch::empty({C, N, 4}, torch::kInt32);
    auto work = torch::empty({C, grid.n_tiles()}, torch::kInt64);
    auto blended = torch::zeros({}, torch::kInt64);
    AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "composite_forward", [&] {
        forward_impl<scalar_t>(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(), opacities.data_ptr<scalar_t>(),
                               values.data_ptr<scalar_t>(), offsets.data_ptr<int64_t>(), ids.data_ptr<int32_t>(),
                               C, N, D, grid, out_value.data_ptr<scalar_t>(),
                               out_transmittance.data_ptr<scalar_t>(), out_last.data_ptr<int32_t>(),
                               boxes.data_ptr<int32_t>(), work.data_ptr<int64_t>(), blended.data_ptr<int64_t>());
    });
    return {out_value, out_transmittance, out_last, blended, boxes, work};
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

// The deterministic backward's schedule, longest jobs first: by decreasing cost (ties by index), each job goes to
// the thread with the least cost so far (ties to the lowest thread); every thread then runs its jobs in index
// order. A job costs its tile's pixels plus the SIMD chunks the forward evaluated there (a tile's fixed work
// measured worth 230-440 chunks at 17 channels). The schedule depends only on the data and the team size, so
// every run sums the same tiles in each thread; unlike contiguous ranges it stays balanced when a few tiles
// hold most of the work.
inline std::vector<std::vector<int64_t>> static_schedule(const int64_t* work, int64_t n_jobs, int team) {
    std::vector<int64_t> order(n_jobs);
    std::iota(order.begin(), order.end(), int64_t(0));
    std::sort(order.begin(), order.end(),
              [&](int64_t a, int64_t b) { return work[a] > work[b] || (work[a] == work[b] && a < b); });
    using Load = std::pair<int64_t, int>;  // (cost so far, thread)
    std::priority_queue<Load, std::vector<Load>, std::greater<Load>> loads;
    for (int thread = 0; thread < team; ++thread) loads.push({0, thread});
    std::vector<std::vector<int64_t>> jobs(team);
    for (const int64_t job : order) {
        const Load lightest = loads.top();
        loads.pop();
        jobs[lightest.second].push_back(job);
        loads.push({lightest.first + kTile * kTile + work[job], lightest.second});
    }
    for (std::vector<int64_t>& list : jobs) std::sort(list.begin(), list.end());
    return jobs;
}

template <typename scalar_t>
void backward_impl(const scalar_t* mean, const scalar_t* conic, const scalar_t* opac, const scalar_t* value,
                   const int64_t* off, const int32_t* id, const int32_t* boxes, const scalar_t* transmittance,
                   const int32_t* last_in, const int64_t* work, const scalar_t* grad_leading,
                   const scalar_t* grad_last, const scalar_t* grad_alpha, int64_t C, int64_t N,
                   int64_t D, const Grid& grid, bool deterministic, scalar_t* g_mean, scalar_t* g_conic,
                   scalar_t* g_opac, scalar_t* g_value) {
    const int64_t n_tiles = grid.n_tiles(), n_jobs = C * n_tiles;
    const int64_t per_copy = C * N * (6 + D);
    const int64_t copy_bytes = std::max<int64_t>(per_copy * int64_t(sizeof(scalar_t)), 1);
    int threads = std::max(1, at::get_num_threads());
    // Deterministic: every thread but the first sums into a private copy (the copies are added in thread order), so
    // only as many threads run as copies fit in the budget. Otherwise the threads share the tiles dynamically, with
    // atomics instead of copies past the budget.
    if (deterministic) threads = int(std::min<int64_t>(threads, 1 + kMaxPrivateGradientBytes / copy_bytes));
    const bool private_copies = threads > 1 && int64_t(threads - 1) * copy_bytes <= kMaxPrivateGradientBytes;
    std::vector<std::vector<scalar_t>> copies(private_copies ? threads - 1 : 0);
    std::vector<std::vector<int64_t>> schedule;  // the deterministic backward's jobs per thread
    std::atomic<int64_t> next_job{0};             // the dynamic backward's next tile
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
        // Tile state at p = row * kRowStride + column, so that a chunk is contiguous; dL/d out is channel-major
        // (gC[d * kTileCells + p]), so that a chunk of one channel is a SIMD vector too. A Gaussian's gradient is summed
        // per lane over its chunks, then over the lanes.
        std::vector<scalar_t> gC(kTileCells * Dp), lane_gv(kChunk * Dp);
        alignas(64) scalar_t T[kTileCells], behind[kTileCells], gAT[kTileCells];
        alignas(64) int32_t last[kTileCells];
        alignas(64) scalar_t weight[kChunk], ra[kChunk], T_front[kChunk], raw[kChunk], vis[kChunk], dot[kChunk];
        alignas(64) int32_t geometric[kChunk];
        alignas(64) scalar_t lane_gmx[kChunk], lane_gmy[kChunk], lane_ga[kChunk], lane_gb[kChunk], lane_gc[kChunk],
            lane_go[kChunk];
        // One loop over this thread's tiles with the tile's work written inline: with the work in a lambda called
        // by both schedules, which reaches every buffer above through its closure, the backward at 256²/50k/17
        // took 88-120 ms instead of 30-34 ms (benchmarks/rasterize.py, 2 threads).
        if (deterministic) {
#pragma omp single
            schedule = static_schedule(work, n_jobs, omp_get_num_threads());
        }
        const std::vector<int64_t>* own_jobs = deterministic ? &schedule[thread] : nullptr;
        size_t own_next = 0;
        for (;;) {
            int64_t job;
            if (own_jobs != nullptr) {  // deterministic: this thread's fixed list
                if (own_next == own_jobs->size()) break;
                job = (*own_jobs)[own_next++];
            } else {  // dynamic: the next tile nobody has taken
                job = next_job.fetch_add(1, std::memory_order_relaxed);
                if (job >= n_jobs) break;
            }
            const int64_t c = job / n_tiles, t = job % n_tiles;
            const int64_t x0 = (t % grid.tiles_x) * kTile, y0 = (t / grid.tiles_x) * kTile;
            const int64_t x1 = std::min(x0 + kTile, grid.width), y1 = std::min(y0 + kTile, grid.height);
            const int64_t begin = off[c * (n_tiles + 1) + t];
            int32_t max_last = 0;
            // Pixels outside the image (and the padding) keep last = 0 (never valid) and finite values for the SIMD chunks.
            std::fill(last, last + kTileCells, 0);
            std::fill(T, T + kTileCells, scalar_t(1));
            std::fill(gAT, gAT + kTileCells, scalar_t(0));
            std::fill(behind, behind + kTileCells, scalar_t(0));
            std::fill(gC.begin(), gC.end(), scalar_t(0));
            for (int64_t y = y0; y < y1; ++y)
                for (int64_t x = x0; x < x1; ++x) {
                    const int64_t p = (y - y0) * kRowStride + (x - x0);
                    const int64_t pix = (c * grid.height + y) * grid.width + x;
                    T[p] = transmittance[pix];
                    gAT[p] = grad_alpha[pix] * transmittance[pix];  // d(1 - T_final)/d alpha_i = T_final / (1 - alpha_i)
                    last[p] = last_in[pix];
                    max_last = std::max(max_last, last[p]);
                    for (int64_t d = 0; d + 1 < D; ++d) gC[d * kTileCells + p] = grad_leading[pix * (D - 1) + d];
                    if (D > 0) gC[(D - 1) * kTileCells + p] = grad_last[pix];
                }
            for (int64_t kk = int64_t(max_last) - 1; kk >= 0; --kk) {
                if (kk >= kPrefetchAhead) {
                    const int64_t ahead = c * N + id[begin + kk - kPrefetchAhead];
                    prefetch_gaussian(mean, conic, opac, value, boxes, ahead, D);
                    prefetch_for_write(sink.mean, sink.conic, sink.opac, sink.value, ahead, D);
                }
                const int64_t g = id[begin + kk];
                const int64_t i = c * N + g;
                int64_t col_begin, col_end, y_begin, y_end;
                box_in_tile(boxes + 4 * i, x0, x1, y0, y1, col_begin, col_end, y_begin, y_end);
                if (y_begin >= y_end || col_begin >= col_end) continue;
                const scalar_t mx = mean[2 * i], my = mean[2 * i + 1];
                const scalar_t ca = conic[3 * i], cb = conic[3 * i + 1], cc = conic[3 * i + 2];
                const scalar_t o = opac[i];
                const scalar_t* v = value + i * D;
                const int32_t entry = int32_t(kk);
                bool touched = false;
                for (int64_t y = y_begin; y < y_end; ++y)
                    for (int64_t col = col_begin; col < col_end; col += kChunk) {
                        const int64_t p0 = (y - y0) * kRowStride + col;
                        scalar_t *Tr = T + p0, *behind_r = behind + p0;
                        const scalar_t* gAT_r = gAT + p0;
                        const int32_t* last_r = last + p0;
                        const scalar_t dy = my - (scalar_t(y) + scalar_t(0.5));
                        uint32_t valid_bits = 0;
                        // The fragments of this chunk that the forward blended, and T in front of them (by division).
#pragma omp simd reduction(| : valid_bits)
                        for (int32_t j = 0; j < kChunk; ++j) {
                            const scalar_t dx = mx - (scalar_t(int32_t(x0 + col) + j) + scalar_t(0.5));
                            const scalar_t sigma = falloff(ca, cb, cc, dx, dy);
                            vis[j] = exp_simd(-sigma);
                            raw[j] = o * vis[j];
                            const scalar_t alpha = std::min(scalar_t(kMaxAlpha), raw[j]);
                            // alpha >= 1/255 exactly when raw >= 1/255; testing raw keeps GCC's vectoriser happy.
                            const bool ok = (entry < last_r[j]) & (sigma >= 0) & (raw[j] >= scalar_t(kAlphaThreshold));
                            ra[j] = scalar_t(1) / (scalar_t(1) - alpha);
                            const scalar_t T_old = Tr[j];  // loaded once: no masked store (see the forward)
                            T_front[j] = T_old * ra[j];
                            Tr[j] = ok ? T_front[j] : T_old;
                            weight[j] = ok ? alpha * T_front[j] : scalar_t(0);
                            // Where o · exp(-sigma) was clamped to 0.999, alpha does not depend on the Gaussian.
                            geometric[j] = ok & (raw[j] <= scalar_t(kMaxAlpha));
                            dot[j] = 0;
                            valid_bits |= uint32_t(ok) << j;
                        }
                        if (valid_bits == 0) continue;
                        if (!touched) {
                            touched = true;
                            std::fill(lane_gv.begin(), lane_gv.end(), scalar_t(0));
                            for (int32_t j = 0; j < kChunk; ++j)
                                lane_gmx[j] = lane_gmy[j] = lane_ga[j] = lane_gb[j] = lane_gc[j] = lane_go[j] = 0;
                        }
                        // dot = dL/d out · value per pixel; dL/d value += weight · dL/d out (weight is 0 where not valid).
                        for (int64_t d = 0; d < D; ++d) {
                            const scalar_t vd = v[d];
                            const scalar_t* gc_d = gC.data() + d * kTileCells + p0;
                            scalar_t* gv_d = lane_gv.data() + d * kChunk;
#pragma omp simd
                            for (int32_t j = 0; j < kChunk; ++j) {
                                dot[j] += gc_d[j] * vd;
                                gv_d[j] += weight[j] * gc_d[j];
                            }
                        }
#pragma omp simd
                        for (int32_t j = 0; j < kChunk; ++j) {
                            const scalar_t dx = mx - (scalar_t(int32_t(x0 + col) + j) + scalar_t(0.5));
                            // d out / d alpha = T v − (what is blended behind) / (1 − alpha), dotted with dL/d out.
                            const scalar_t g_alpha = gAT_r[j] * ra[j] + T_front[j] * dot[j] - ra[j] * behind_r[j];
                            behind_r[j] += weight[j] != 0 ? weight[j] * dot[j] : scalar_t(0);  // weight > 0 where valid
                            // Zeros elsewhere, selected (raw may be huge there); the sums below multiply them by
                            // finite factors (the tile is within the Gaussian's radius, so dx, dy are not huge).
                            // Selecting each sum instead stops GCC from vectorising this loop.
                            const scalar_t g_vis = geometric[j] ? g_alpha : scalar_t(0);
                            const scalar_t g_sigma = geometric[j] ? -raw[j] * g_alpha : scalar_t(0);
                            lane_go[j] += vis[j] * g_vis;
                            lane_ga[j] += scalar_t(0.5) * g_sigma * dx * dx;
                            lane_gb[j] += g_sigma * dx * dy;
                            lane_gc[j] += scalar_t(0.5) * g_sigma * dy * dy;
                            lane_gmx[j] += g_sigma * (ca * dx + cb * dy);
                            lane_gmy[j] += g_sigma * (cb * dx + cc * dy);
                        }
                    }
                if (!touched) continue;
                scalar_t gmx = 0, gmy = 0, ga = 0, gb = 0, gc = 0, go = 0;
#pragma omp simd reduction(+ : gmx, gmy, ga, gb, gc, go)
                for (int32_t j = 0; j < kChunk; ++j) {
                    gmx += lane_gmx[j], gmy += lane_gmy[j], ga += lane_ga[j];
                    gb += lane_gb[j], gc += lane_gc[j], go += lane_go[j];
                }
                sink.add(sink.mean + 2 * i, gmx);
                sink.add(sink.mean + 2 * i + 1, gmy);
                sink.add(sink.conic + 3 * i, ga);
                sink.add(sink.conic + 3 * i + 1, gb);
                sink.add(sink.conic + 3 * i + 2, gc);
                sink.add(sink.opac + i, go);
                for (int64_t d = 0; d < D; ++d) {
                    scalar_t sum = 0;
#pragma omp simd reduction(+ : sum)
                    for (int32_t j = 0; j < kChunk; ++j) sum += lane_gv[d * kChunk + j];
                    sink.add(sink.value + i * D + d, sum);
                }
            }
        }
    }
    const int64_t CN = C * N;
    for (const std::vector<scalar_t>& copy : copies) {
        if (copy.empty()) continue;  // OpenMP gave the region fewer threads than asked for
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
                                              torch::Tensor boxes, torch::Tensor work, torch::Tensor transmittance,
                                              torch::Tensor last, torch::Tensor grad_leading, torch::Tensor grad_last,
                                              torch::Tensor grad_alpha, int64_t width, int64_t height,
                                              bool deterministic) {
    const Grid grid = make_grid(width, height);
    const int64_t C = means2d.size(0), N = means2d.size(1), D = values.size(2);
    means2d = means2d.contiguous(), conics = conics.contiguous(), opacities = opacities.contiguous();
    values = values.contiguous(), grad_leading = grad_leading.contiguous(), grad_last = grad_last.contiguous();
    TORCH_CHECK(D >= 1 && grad_leading.numel() == C * height * width * (D - 1) && grad_last.numel() == C * height * width,
                "composite_backward: gradients must be (C, H, W, D - 1) and (C, H, W, 1)");
    grad_alpha = grad_alpha.contiguous(), transmittance = transmittance.contiguous(), last = last.contiguous();
    boxes = boxes.contiguous();
    TORCH_CHECK(boxes.numel() == C * N * 4, "composite_backward: boxes must be composite_forward's (C, N, 4)");
    work = work.contiguous();
    TORCH_CHECK(work.numel() == C * grid.n_tiles(), "composite_backward: work must be composite_forward's (C, n_tiles)");
    auto g_mean = torch::zeros_like(means2d), g_conic = torch::zeros_like(conics);
    auto g_opac = torch::zeros_like(opacities), g_value = torch::zeros_like(values);
    AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "composite_backward", [&] {
        backward_impl<scalar_t>(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(), opacities.data_ptr<scalar_t>(),
                                values.data_ptr<scalar_t>(), offsets.data_ptr<int64_t>(), ids.data_ptr<int32_t>(),
                                boxes.data_ptr<int32_t>(), transmittance.data_ptr<scalar_t>(), last.data_ptr<int32_t>(),
                                work.data_ptr<int64_t>(), grad_leading.data_ptr<scalar_t>(), grad_last.data_ptr<scalar_t>(),
                                grad_alpha.data_ptr<scalar_t>(), C, N, D, grid, deterministic,
                                g_mean.data_ptr<scalar_t>(), g_conic.data_ptr<scalar_t>(), g_opac.data_ptr<scalar_t>(),
                                g_value.data_ptr<scalar_t>());
    });
    return {g_mean, g_conic, g_opac, g_value};
}


// ---- EWA projection (the same formulas, in the same order, as projection.py) ----

// Per-camera constants of the pinhole projection.
template <typename scalar_t>
struct PinholeCamera {
    scalar_t rot[9], trans[3], fx, fy, cx, cy, lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg;

    PinholeCamera(const scalar_t* viewmat, const scalar_t* K, int64_t width, int64_t height) {
        for (int r = 0; r < 3; ++r) {
            for (int k = 0; k < 3; ++k) rot[3 * r + k] = viewmat[4 * r + k];
            trans[r] = viewmat[4 * r + 3];
        }
        fx = K[0], fy = K[4], cx = K[2], cy = K[5];
        const scalar_t tan_fovx = scalar_t(0.5 * double(width)) / fx, tan_fovy = scalar_t(0.5 * double(height)) / fy;
        lim_x_pos = (scalar_t(width) - cx) / fx + scalar_t(0.3) * tan_fovx;
        lim_x_neg = cx / fx + scalar_t(0.3) * tan_fovx;
        lim_y_pos = (scalar_t(height) - cy) / fy + scalar_t(0.3) * tan_fovy;
        lim_y_neg = cy / fy + scalar_t(0.3) * tan_fovy;
    }
};

// Normalised quaternion (w, x, y, z), F.normalize's rule: q / max(|q|, 1e-12).
template <typename scalar_t>
inline void normalised_quat(const scalar_t* q, scalar_t* out, scalar_t& norm) {
    norm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    const scalar_t d = std::max(norm, scalar_t(1e-12));
    for (int k = 0; k < 4; ++k) out[k] = q[k] / d;
}

template <typename scalar_t>
inline void rotmat(const scalar_t* q, scalar_t* R) {
    const scalar_t w = q[0], x = q[1], y = q[2], z = q[3];
    R[0] = 1 - 2 * (y * y + z * z), R[1] = 2 * (x * y - w * z), R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z), R[4] = 1 - 2 * (x * x + z * z), R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y), R[7] = 2 * (y * z + w * x), R[8] = 1 - 2 * (x * x + y * y);
}

// Everything the projection of one Gaussian into one camera computes, kept for the backward.
template <typename scalar_t>
struct ProjectedGaussian {
    scalar_t mc[3];          // camera-space mean
    scalar_t r[9];           // rows of M = R_view R_q S
    scalar_t s00, s01, s02, s11, s12, s22;
    scalar_t z_safe, rz, u, v, clamped_u, clamped_v, tx, ty, j00, j11, j02, j12, a, b, c, det;
    bool in_depth;

    ProjectedGaussian(const PinholeCamera<scalar_t>& cam, const scalar_t* mean, const scalar_t* m_world, scalar_t near,
                      scalar_t far, scalar_t eps2d) {
        for (int i = 0; i < 3; ++i) {
            mc[i] = cam.rot[3 * i] * mean[0] + cam.rot[3 * i + 1] * mean[1] + cam.rot[3 * i + 2] * mean[2] + cam.trans[i];
            for (int k = 0; k < 3; ++k)
                r[3 * i + k] = cam.rot[3 * i] * m_world[k] + cam.rot[3 * i + 1] * m_world[3 + k] + cam.rot[3 * i + 2] * m_world[6 + k];
        }
        const scalar_t* r0 = r;
        const scalar_t* r1 = r + 3;
        const scalar_t* r2 = r + 6;
        s00 = r0[0] * r0[0] + r0[1] * r0[1] + r0[2] * r0[2];
        s01 = r0[0] * r1[0] + r0[1] * r1[1] + r0[2] * r1[2];
        s02 = r0[0] * r2[0] + r0[1] * r2[1] + r0[2] * r2[2];
        s11 = r1[0] * r1[0] + r1[1] * r1[1] + r1[2] * r1[2];
        s12 = r1[0] * r2[0] + r1[1] * r2[1] + r1[2] * r2[2];
        s22 = r2[0] * r2[0] + r2[1] * r2[1] + r2[2] * r2[2];
        const scalar_t x = mc[0], y = mc[1], z = mc[2];
        in_depth = z >= near && z <= far;
        z_safe = in_depth ? z : scalar_t(1);
        rz = scalar_t(1) / z_safe;
        u = x * rz, v = y * rz;
        clamped_u = std::min(cam.lim_x_pos, std::max(-cam.lim_x_neg, u));
        clamped_v = std::min(cam.lim_y_pos, std::max(-cam.lim_y_neg, v));
        tx = z_safe * clamped_u, ty = z_safe * clamped_v;
        j00 = cam.fx * rz, j11 = cam.fy * rz;
        j02 = -cam.fx * tx * rz * rz, j12 = -cam.fy * ty * rz * rz;
        a = j00 * j00 * s00 + 2 * j00 * j02 * s02 + j02 * j02 * s22 + eps2d;
        b = j00 * j11 * s01 + j00 * j12 * s02 + j02 * j11 * s12 + j02 * j12 * s22;
        c = j11 * j11 * s11 + 2 * j11 * j12 * s12 + j12 * j12 * s22 + eps2d;
        det = a * c - b * b;
    }
};

// d min(hi, max(lo, u)) / du with torch's tie rule (half the gradient to each side of an equality).
template <typename scalar_t>
inline scalar_t clamp_grad(scalar_t u, scalar_t lo, scalar_t hi) {
    const scalar_t inner = u > lo ? scalar_t(1) : (u == lo ? scalar_t(0.5) : scalar_t(0));
    const scalar_t m = std::max(lo, u);
    const scalar_t outer = m < hi ? scalar_t(1) : (m == hi ? scalar_t(0.5) : scalar_t(0));
    return inner * outer;
}

template <typename scalar_t>
inline void world_factor(const scalar_t* quat, const scalar_t* scale, scalar_t* m_world) {
    scalar_t qn[4], norm;
    normalised_quat(quat, qn, norm);
    rotmat(qn, m_world);
    for (int i = 0; i < 3; ++i)
        for (int k = 0; k < 3; ++k) m_world[3 * i + k] *= scale[k];
}

// Returns (means2d (C,N,2), conics (C,N,3), depths (C,N), radii (C,N,2) int32, valid (C,N) bool).
std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                           torch::Tensor opacities, torch::Tensor viewmats, torch::Tensor Ks,
                                           int64_t width, int64_t height, double near_plane, double far_plane,
                                           double eps2d) {
    means = means.contiguous(), quats = quats.contiguous(), scales = scales.contiguous();
    opacities = opacities.contiguous(), viewmats = viewmats.contiguous(), Ks = Ks.contiguous();
    const int64_t C = viewmats.size(0), N = means.size(0);
    auto options = means.options();
    auto means2d = torch::empty({C, N, 2}, options), conics = torch::empty({C, N, 3}, options);
    auto depths = torch::empty({C, N}, options);
    auto radii = torch::empty({C, N, 2}, torch::kInt32), valid = torch::empty({C, N}, torch::kBool);
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_forward", [&] {
        const scalar_t* mean = means.data_ptr<scalar_t>();
        const scalar_t* quat = quats.data_ptr<scalar_t>();
        const scalar_t* scale = scales.data_ptr<scalar_t>();
        const scalar_t* opac = opacities.data_ptr<scalar_t>();
        scalar_t* out_mean = means2d.data_ptr<scalar_t>();
        scalar_t* out_conic = conics.data_ptr<scalar_t>();
        scalar_t* out_depth = depths.data_ptr<scalar_t>();
        int32_t* out_radius = radii.data_ptr<int32_t>();
        bool* out_valid = valid.data_ptr<bool>();
        std::vector<PinholeCamera<scalar_t>> cams;
        for (int64_t c = 0; c < C; ++c)
            cams.emplace_back(viewmats.data_ptr<scalar_t>() + 16 * c, Ks.data_ptr<scalar_t>() + 9 * c, width, height);
        const scalar_t near = scalar_t(near_plane), far = scalar_t(far_plane), eps = scalar_t(eps2d);
        const scalar_t threshold = scalar_t(kAlphaThreshold), max_extend = scalar_t(3.33);
        const int threads = at::get_num_threads();  // pragmas inside the dispatch macro are written as _Pragma
        _Pragma("omp parallel for schedule(static) num_threads(threads)")
        for (int64_t g = 0; g < N; ++g) {
            scalar_t m_world[9];
            world_factor(quat + 4 * g, scale + 3 * g, m_world);
            const scalar_t o = opac[g];
            // gsplat's opacity-aware extend, in projection.py's operation order
            const scalar_t extend =
                std::min(std::sqrt(scalar_t(2) * std::log(std::max(o, threshold) / threshold)), max_extend);
            for (int64_t c = 0; c < C; ++c) {
                const PinholeCamera<scalar_t>& cam = cams[c];
                const ProjectedGaussian<scalar_t> p(cam, mean + 3 * g, m_world, near, far, eps);
                const int64_t i = c * N + g;
                const scalar_t mx = cam.fx * p.mc[0] * p.rz + cam.cx, my = cam.fy * p.mc[1] * p.rz + cam.cy;
                out_depth[i] = p.mc[2];
                bool ok = p.in_depth && p.det > 0 && std::isfinite(p.det) && std::isfinite(mx) && std::isfinite(my) &&
                          o >= threshold;
                scalar_t rx = std::ceil(extend * std::sqrt(std::max(p.a, scalar_t(0))));
                scalar_t ry = std::ceil(extend * std::sqrt(std::max(p.c, scalar_t(0))));
                ok = ok && (mx + rx > 0) && (mx - rx < scalar_t(width)) && (my + ry > 0) && (my - ry < scalar_t(height));
                out_valid[i] = ok;
                if (ok) {
                    auto finite = [](scalar_t v) { return std::isnan(v) ? scalar_t(0) : std::min(v, scalar_t(1 << 30)); };
                    out_radius[2 * i] = int32_t(finite(rx)), out_radius[2 * i + 1] = int32_t(finite(ry));
                    out_mean[2 * i] = mx, out_mean[2 * i + 1] = my;
                    out_conic[3 * i] = p.c / p.det, out_conic[3 * i + 1] = -p.b / p.det, out_conic[3 * i + 2] = p.a / p.det;
                } else {
                    out_radius[2 * i] = out_radius[2 * i + 1] = 0;
                    out_mean[2 * i] = out_mean[2 * i + 1] = 0;
                    out_conic[3 * i] = out_conic[3 * i + 1] = out_conic[3 * i + 2] = 0;
                }
            }
        }
    });
    return {means2d, conics, depths, radii, valid};
}

// Gradients w.r.t. (means (N,3), quats (N,4), scales (N,3)) from those w.r.t. means2d, conics and depths,
// summed over the cameras; parallel over Gaussians, so no two threads write the same gradient.
std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                            torch::Tensor viewmats, torch::Tensor Ks, torch::Tensor valid,
                                            torch::Tensor grad_means2d, torch::Tensor grad_conics,
                                            torch::Tensor grad_depths, int64_t width, int64_t height,
                                            double near_plane, double far_plane, double eps2d) {
    means = means.contiguous(), quats = quats.contiguous(), scales = scales.contiguous();
    viewmats = viewmats.contiguous(), Ks = Ks.contiguous(), valid = valid.contiguous();
    grad_means2d = grad_means2d.contiguous(), grad_conics = grad_conics.contiguous();
    grad_depths = grad_depths.contiguous();
    const int64_t C = viewmats.size(0), N = means.size(0);
    auto g_means = torch::empty_like(means), g_quats = torch::empty_like(quats), g_scales = torch::empty_like(scales);
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_backward", [&] {
        const scalar_t* mean = means.data_ptr<scalar_t>();
        const scalar_t* quat = quats.data_ptr<scalar_t>();
        const scalar_t* scale = scales.data_ptr<scalar_t>();
        const bool* is_valid = valid.data_ptr<bool>();
        const scalar_t* gm2 = grad_means2d.data_ptr<scalar_t>();
        const scalar_t* gcon = grad_conics.data_ptr<scalar_t>();
        const scalar_t* gdep = grad_depths.data_ptr<scalar_t>();
        scalar_t* out_gm = g_means.data_ptr<scalar_t>();
        scalar_t* out_gq = g_quats.data_ptr<scalar_t>();
        scalar_t* out_gs = g_scales.data_ptr<scalar_t>();
        std::vector<PinholeCamera<scalar_t>> cams;
        for (int64_t c = 0; c < C; ++c)
            cams.emplace_back(viewmats.data_ptr<scalar_t>() + 16 * c, Ks.data_ptr<scalar_t>() + 9 * c, width, height);
        const scalar_t near = scalar_t(near_plane), far = scalar_t(far_plane), eps = scalar_t(eps2d);
        const int threads = at::get_num_threads();
        _Pragma("omp parallel for schedule(static) num_threads(threads)")
        for (int64_t g = 0; g < N; ++g) {
            scalar_t qn[4], norm, R[9], m_world[9];
            normalised_quat(quat + 4 * g, qn, norm);
            rotmat(qn, R);
            const scalar_t* s = scale + 3 * g;
            for (int i = 0; i < 3; ++i)
                for (int k = 0; k < 3; ++k) m_world[3 * i + k] = R[3 * i + k] * s[k];
            scalar_t g_mean[3] = {0, 0, 0}, g_mw[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
            for (int64_t c = 0; c < C; ++c) {
                const int64_t i = c * N + g;
                const PinholeCamera<scalar_t>& cam = cams[c];
                scalar_t g_mc[3] = {0, 0, 0};
                g_mc[2] = gdep[i];  // depths = camera-space z, for every Gaussian
                if (is_valid[i]) {
                    const ProjectedGaussian<scalar_t> p(cam, mean + 3 * g, m_world, near, far, eps);
                    // conics (c, -b, a) / det
                    const scalar_t g0 = gcon[3 * i], g1 = gcon[3 * i + 1], g2 = gcon[3 * i + 2];
                    const scalar_t inv_det = scalar_t(1) / p.det;
                    const scalar_t g_det = -(g0 * p.c - g1 * p.b + g2 * p.a) * inv_det * inv_det;
                    const scalar_t ga = g2 * inv_det + g_det * p.c;
                    const scalar_t gb = -g1 * inv_det - 2 * g_det * p.b;
                    const scalar_t gc = g0 * inv_det + g_det * p.a;
                    // a, b, c -> J and Σ_cam
                    const scalar_t j00 = p.j00, j11 = p.j11, j02 = p.j02, j12 = p.j12;
                    const scalar_t g_j00 = ga * (2 * j00 * p.s00 + 2 * j02 * p.s02) + gb * (j11 * p.s01 + j12 * p.s02);
                    const scalar_t g_j02 = ga * (2 * j00 * p.s02 + 2 * j02 * p.s22) + gb * (j11 * p.s12 + j12 * p.s22);
                    const scalar_t g_j11 = gb * (j00 * p.s01 + j02 * p.s12) + gc * (2 * j11 * p.s11 + 2 * j12 * p.s12);
                    const scalar_t g_j12 = gb * (j00 * p.s02 + j02 * p.s22) + gc * (2 * j11 * p.s12 + 2 * j12 * p.s22);
                    const scalar_t g_s00 = ga * j00 * j00, g_s11 = gc * j11 * j11;
                    const scalar_t g_s01 = gb * j00 * j11;
                    const scalar_t g_s02 = ga * 2 * j00 * j02 + gb * j00 * j12;
                    const scalar_t g_s12 = gb * j02 * j11 + gc * 2 * j11 * j12;
                    const scalar_t g_s22 = ga * j02 * j02 + gb * j02 * j12 + gc * j12 * j12;
                    // J -> rz, tx, ty; means2d -> x, y, rz
                    const scalar_t rz = p.rz, rz2 = p.rz * p.rz;
                    const scalar_t gmx = gm2[2 * i], gmy = gm2[2 * i + 1];
                    scalar_t g_rz = cam.fx * g_j00 + cam.fy * g_j11 - 2 * cam.fx * p.tx * rz * g_j02 -
                                    2 * cam.fy * p.ty * rz * g_j12 + gmx * cam.fx * p.mc[0] + gmy * cam.fy * p.mc[1];
                    const scalar_t g_tx = -cam.fx * rz2 * g_j02, g_ty = -cam.fy * rz2 * g_j12;
                    const scalar_t x = p.mc[0], y = p.mc[1];
                    // tx = z_safe · clamp(u), u = x · rz
                    scalar_t g_zsafe = p.clamped_u * g_tx + p.clamped_v * g_ty;
                    const scalar_t g_u = p.z_safe * g_tx * clamp_grad(p.u, -cam.lim_x_neg, cam.lim_x_pos);
                    const scalar_t g_v = p.z_safe * g_ty * clamp_grad(p.v, -cam.lim_y_neg, cam.lim_y_pos);
                    g_mc[0] += gmx * cam.fx * rz + g_u * rz;
                    g_mc[1] += gmy * cam.fy * rz + g_v * rz;
                    g_rz += g_u * x + g_v * y;
                    g_zsafe += -rz2 * g_rz;
                    if (p.in_depth) g_mc[2] += g_zsafe;
                    // Σ_cam = r rᵀ -> rows of M_cam -> M_world = R_viewᵀ g
                    const scalar_t* r0 = p.r;
                    const scalar_t* r1 = p.r + 3;
                    const scalar_t* r2 = p.r + 6;
                    scalar_t g_r[9];
                    for (int k = 0; k < 3; ++k) {
                        g_r[k] = 2 * g_s00 * r0[k] + g_s01 * r1[k] + g_s02 * r2[k];
                        g_r[3 + k] = g_s01 * r0[k] + 2 * g_s11 * r1[k] + g_s12 * r2[k];
                        g_r[6 + k] = g_s02 * r0[k] + g_s12 * r1[k] + 2 * g_s22 * r2[k];
                    }
                    for (int j = 0; j < 3; ++j)
                        for (int k = 0; k < 3; ++k)
                            g_mw[3 * j + k] += cam.rot[j] * g_r[k] + cam.rot[3 + j] * g_r[3 + k] + cam.rot[6 + j] * g_r[6 + k];
                }
                for (int j = 0; j < 3; ++j)
                    g_mean[j] += cam.rot[j] * g_mc[0] + cam.rot[3 + j] * g_mc[1] + cam.rot[6 + j] * g_mc[2];
            }
            scalar_t gR[9];
            for (int k = 0; k < 3; ++k) {
                out_gs[3 * g + k] = g_mw[k] * R[k] + g_mw[3 + k] * R[3 + k] + g_mw[6 + k] * R[6 + k];
                for (int i = 0; i < 3; ++i) gR[3 * i + k] = g_mw[3 * i + k] * s[k];
            }
            for (int j = 0; j < 3; ++j) out_gm[3 * g + j] = g_mean[j];
            const scalar_t w = qn[0], x = qn[1], y = qn[2], z = qn[3];
            scalar_t gq[4];
            gq[0] = 2 * (-z * gR[1] + y * gR[2] + z * gR[3] - x * gR[5] - y * gR[6] + x * gR[7]);
            gq[1] = 2 * (y * gR[1] + z * gR[2] + y * gR[3] - 2 * x * gR[4] - w * gR[5] + z * gR[6] + w * gR[7] - 2 * x * gR[8]);
            gq[2] = 2 * (-2 * y * gR[0] + x * gR[1] + w * gR[2] + x * gR[3] + z * gR[5] - w * gR[6] + z * gR[7] - 2 * y * gR[8]);
            gq[3] = 2 * (-2 * z * gR[0] - w * gR[1] + x * gR[2] + w * gR[3] - 2 * z * gR[4] + y * gR[5] + x * gR[6] + y * gR[7]);
            // through q / max(|q|, eps)
            if (norm > scalar_t(1e-12)) {
                const scalar_t dot = qn[0] * gq[0] + qn[1] * gq[1] + qn[2] * gq[2] + qn[3] * gq[3];
                for (int k = 0; k < 4; ++k) out_gq[4 * g + k] = (gq[k] - qn[k] * dot) / norm;
            } else {
                for (int k = 0; k < 4; ++k) out_gq[4 * g + k] = gq[k] / scalar_t(1e-12);
            }
        }
    });
    return {g_means, g_quats, g_scales};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("bin_gaussians", &bin_gaussians, "Tile lists of Gaussians, depth-sorted per tile");
    m.def("composite_forward", &composite_forward, "Front-to-back blending per tile");
    m.def("composite_backward", &composite_backward, "Back-to-front gradient of the blending");
    m.def("project_forward", &project_forward, "EWA projection of 3D Gaussians into pinhole cameras");
    m.def("project_backward", &project_backward, "Gradient of the EWA projection");
}
