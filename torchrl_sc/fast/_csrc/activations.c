/* Native kernels for the population's no-gradient forward passes:
 *   bias + ELU (alpha = 1), in place, for the critic's hidden layers;
 *   the critic's first layer from a precomputed state part and the actions, with ELU;
 *   the critic's last hidden layer (bias [+ LayerNorm] + ELU) with its one-output layer (Q);
 *   LayerNorm + per-network affine + tanh, in place, for the actors' hidden layers;
 *   a whole stack of small MLPs (every actor of the population) in one call.
 *
 * torchrl_sc/native.py compiles this file with the system C compiler on first use and
 * calls it through ctypes; nothing here depends on Python or PyTorch headers. The
 * arithmetic is written with GCC / Clang vector extensions on vectors of the CPU's width
 * (16 floats with AVX-512, 8 with AVX2, 4 with SSE / NEON; AVX-512 intrinsics where they
 * save instructions): one pass over the activations instead of the four element-wise
 * passes (bias, clamp, exp, max) that the PyTorch ops need. Rows whose width is not a
 * multiple of the vector width end in a partial vector (masked loads and stores with
 * AVX-512, a small buffer otherwise).
 *
 * Row i of the [rows, cols] activations gets bias row (i / repeat) % period:
 *   period = 1                 one bias vector for all rows (nn.Linear);
 *   repeat = 1, period = P     a [P, cols] matrix repeated over groups of P rows (the
 *                              first layer's state part, shared by every actor);
 *   repeat = B, period = m     one bias vector per stacked network of B rows (TD3's twins).
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

int torchrl_sc_abi_version(void) { return 6; }

/* ------------------------------------------------------------------ vectors */
/* The CPU's own vector width: 16 floats with AVX-512, 8 with AVX, 4 otherwise (SSE, NEON).
 * (One 16-float type everywhere made AVX2 / SSE builds 20-30x slower: the compiler split
 * every operation and the register blocks below spilled.) */
#if defined(__AVX512F__)
#define VBYTES 64
#elif defined(__AVX__)
#define VBYTES 32
#else
#define VBYTES 16
#endif
enum { VL = VBYTES / 4 };
#define INLINE inline __attribute__((always_inline))
typedef float vf __attribute__((vector_size(VBYTES)));
typedef int32_t vi __attribute__((vector_size(VBYTES)));
typedef uint32_t vu __attribute__((vector_size(VBYTES)));
typedef uint16_t vh __attribute__((vector_size(VBYTES / 2)));

static INLINE vf splat(float x) {
    vf v;
    for (int i = 0; i < VL; ++i)
        v[i] = x;
    return v;
}
static INLINE vf load(const float *p) { vf v; memcpy(&v, p, sizeof v); return v; }
static INLINE void store(float *p, vf v) { memcpy(p, &v, sizeof v); }
#if defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VL__)
/* masked loads and stores: a partial vector without a call to memcpy */
static INLINE vf load_part(const float *p, int64_t n) {
    return (vf)_mm512_maskz_loadu_ps((__mmask16)((1u << n) - 1u), p);
}
static INLINE void store_part(float *p, vf v, int64_t n) {
    _mm512_mask_storeu_ps(p, (__mmask16)((1u << n) - 1u), (__m512)v);
}
static INLINE vf load_part_bf16(const uint16_t *p, int64_t n) {
    vh h = (vh)_mm256_maskz_loadu_epi16((__mmask16)((1u << n) - 1u), p);
    return (vf)(__builtin_convertvector(h, vu) << 16);
}
static INLINE void store_part_vh(uint16_t *p, vh h, int64_t n) {
    _mm256_mask_storeu_epi16(p, (__mmask16)((1u << n) - 1u), (__m256i)h);
}
#else
static INLINE vf load_part(const float *p, int64_t n) {
    float buf[VL] = {0};
    for (int64_t i = 0; i < n; ++i)
        buf[i] = p[i];
    return load(buf);
}
static INLINE void store_part(float *p, vf v, int64_t n) {
    for (int64_t i = 0; i < n; ++i)
        p[i] = v[i];
}
static INLINE vf load_part_bf16(const uint16_t *p, int64_t n) {
    vh h = {0};
    for (int64_t i = 0; i < n; ++i)
        h[i] = p[i];
    return (vf)(__builtin_convertvector(h, vu) << 16);
}
static INLINE void store_part_vh(uint16_t *p, vh h, int64_t n) {
    for (int64_t i = 0; i < n; ++i)
        p[i] = h[i];
}
#endif
/* bfloat16 is the upper half of a float32 */
static INLINE vf load_bf16(const uint16_t *p) {
    vh h;
    memcpy(&h, p, sizeof h);
    return (vf)(__builtin_convertvector(h, vu) << 16);
}
/* round to nearest even, NaN kept a (quiet) NaN as in PyTorch's conversion (rounding
 * could carry a NaN's mantissa into the sign bit); one instruction where the CPU has
 * AVX512_BF16, a few integer operations otherwise */
static INLINE vh to_bf16(vf v) {
#if defined(__AVX512BF16__)
    return (vh)_mm512_cvtneps_pbh((__m512)v);
#else
    vu u = (vu)v;
    const vu nan = (vu)(v != v);
    u += 0x7FFFu + ((u >> 16) & 1u);
    u = (u & ~nan) | (0x7FC00000u & nan);
    return __builtin_convertvector(u >> 16, vh);
#endif
}
static INLINE void store_bf16(uint16_t *p, vf v) {
    vh h = to_bf16(v);
    memcpy(p, &h, sizeof h);
}
static INLINE void store_part_bf16(uint16_t *p, vf v, int64_t n) { store_part_vh(p, to_bf16(v), n); }
static INLINE vf select(vi mask, vf a, vf b) { return (vf)(((vi)a & mask) | ((vi)b & ~mask)); }
static INLINE vi lanes_below(int64_t n) {
    vi iota;
    for (int i = 0; i < VL; ++i)
        iota[i] = i;
    return iota < (int32_t)n;
}
/* min / max that keep a NaN of their first argument (as PyTorch's clamp, relu, elu and
 * tanh do): every use below passes the activation first and a constant or a function of
 * it second. (select(a > b, a, b) turned a NaN activation into b: a NaN weight came out of
 * the ELU / ReLU / tanh as a finite value.) The AVX-512 instructions return their second
 * operand when either is NaN. */
#if defined(__AVX512F__)
static INLINE vf vmin(vf a, vf b) { return (vf)_mm512_min_ps((__m512)b, (__m512)a); }
static INLINE vf vmax(vf a, vf b) { return (vf)_mm512_max_ps((__m512)b, (__m512)a); }
#else
static INLINE vf vmin(vf a, vf b) { return select(b < a, b, a); }
static INLINE vf vmax(vf a, vf b) { return select(b > a, b, a); }
#endif
static INLINE float hsum(vf v) { /* a tree, not a chain of VL - 1 dependent adds */
    float a[VL];
    memcpy(a, &v, sizeof a);
    for (int s = VL / 2; s > 0; s >>= 1)
        for (int l = 0; l < s; ++l)
            a[l] += a[l + s];
    return a[0];
}

/* e^x for x <= 0, as 2^n * e^r with n = round(x / ln2) and r = x - n ln2 in
 * [-ln2/2, ln2/2], e^r by a Taylor polynomial of the given degree: 6 gives a relative
 * error of ~1e-7 (float32), 4 gives ~4e-5 (enough for bfloat16's 4e-3). One fused
 * multiply-add computes r: its error, n * 2e-9, only matters where e^x < 2^-100. x is
 * clamped to -87 (e^-87 ~ 1.6e-38, the smallest normal float's order). */
static INLINE vf exp_nonpositive(vf x, const int degree) {
    x = vmax(x, splat(-87.0f));
#if defined(__AVX512F__)
    /* rounding and 2^n as one instruction each (roundscale, scalef) */
    const vf n = (vf)_mm512_roundscale_ps((__m512)(x * 1.44269504088896341f), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
#else
    const float magic = 12582912.0f; /* 1.5 * 2^23: adding it rounds to an integer */
    const vf t = x * 1.44269504088896341f + magic;
    const vf n = t - magic;
#endif
    const vf r = x - n * 0.693147180559945309f;
    vf p;
    if (degree >= 6) {
        p = splat(1.0f / 720.0f);
        p = p * r + 1.0f / 120.0f;
        p = p * r + 1.0f / 24.0f;
    } else {
        p = splat(1.0f / 24.0f);
    }
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
#if defined(__AVX512F__)
    return (vf)_mm512_scalef_ps((__m512)p, (__m512)n);
#else
    const vi scale = ((vi)t - 0x4B400000 + 127) << 23; /* 2^n from t's mantissa, which holds n */
    return p * (vf)scale;
#endif
}

/* elu(z) = max(z, e^min(z, 0) - 1): for z > 0 the second term is 0, for z <= 0 it is
 * >= z (e^z >= 1 + z), so no select is needed */
static INLINE vf elu(vf z, const int degree) {
    return vmax(z, exp_nonpositive(vmin(z, splat(0.0f)), degree) - 1.0f);
}

/* 1 / d: the 14-bit hardware estimate and one Newton step (~1e-8 relative) where the CPU
 * has AVX-512, instead of a division, which is several times slower */
static INLINE vf reciprocal(vf d) {
#if defined(__AVX512F__)
    vf e = (vf)_mm512_rcp14_ps((__m512)d);
    return e * (2.0f - d * e);
#else
    return 1.0f / d;
#endif
}

/* tanh as the rational minimax approximation p(y) / q(y) (odd degree-13 / even degree-6
 * polynomials, the coefficients of Eigen's float tanh) on y clamped to [-7.905, 7.905],
 * where it reaches +-1 in float32: a relative error below 4e-7 everywhere, including
 * |y| -> 0 (p / q -> y * (1 - 1.3e-7)), and no exponential. */
static INLINE vf tanh_(vf y) {
    const vf x = vmin(vmax(y, splat(-7.90531110763549805f)), splat(7.90531110763549805f));
    const vf x2 = x * x;
    vf p = x2 * -2.76076847742355e-16f + 2.00018790482477e-13f;
    p = p * x2 + -8.60467152213735e-11f;
    p = p * x2 + 5.12229709037114e-08f;
    p = p * x2 + 1.48572235717979e-05f;
    p = p * x2 + 6.37261928875436e-04f;
    p = p * x2 + 4.89352455891786e-03f;
    p = p * x;
    vf q = x2 * 1.19825839466702e-06f + 1.18534705686654e-04f;
    q = q * x2 + 2.26843463243900e-03f;
    q = q * x2 + 4.89352518554385e-03f;
    return p * reciprocal(q);
}

enum { ACT_NONE = 0, ACT_ELU = 1, ACT_RELU = 2, ACT_TANH = 3 };

static INLINE vf activate(vf v, const int act, const int degree) {
    switch (act) {
    case ACT_ELU: return elu(v, degree);
    case ACT_RELU: return vmax(v, splat(0.0f));
    case ACT_TANH: return tanh_(v);
    default: return v;
    }
}

/* BODY once per activation, with A the activation as a constant: the switch is outside
 * the loops, and activate(v, A, ...) compiles to that activation's code alone. */
#define DISPATCH_ACT(act, A, ...)                                   \
    switch (act) {                                                  \
    case ACT_ELU: { enum { A = ACT_ELU }; __VA_ARGS__; } break;     \
    case ACT_RELU: { enum { A = ACT_RELU }; __VA_ARGS__; } break;   \
    case ACT_TANH: { enum { A = ACT_TANH }; __VA_ARGS__; } break;   \
    default: { enum { A = ACT_NONE }; __VA_ARGS__; } break;         \
    }

/* Bias row of the next row: counters instead of (i / repeat) % period, whose two integer
 * divisions per row cost as much as a 64-wide row's arithmetic. */
#define NEXT_BIAS_ROW(rep, brow, repeat, period) \
    do {                                         \
        if (++(rep) == (repeat)) {               \
            (rep) = 0;                           \
            if (++(brow) == (period))            \
                (brow) = 0;                      \
        }                                        \
    } while (0)

/* ------------------------------------------------------------------ bias + ELU */
/* h[i, :] = elu(h[i, :] + bias[brow, :]) for float32 (SFX f32) or bfloat16 (SFX bf16)
 * storage; the arithmetic is float32 either way. */
#define BIAS_ELU_BODY(SFX, DEG)                                                          \
    int64_t rep = 0, brow = 0;                                                           \
    for (int64_t i = 0; i < rows; ++i) {                                                 \
        T *restrict row = h + i * cols;                                                  \
        const T *restrict b = bias + brow * cols;                                        \
        int64_t j = 0;                                                                   \
        for (; j + VL <= cols; j += VL)                                                  \
            STORE_##SFX(row + j, elu(LOAD_##SFX(row + j) + LOAD_##SFX(b + j), DEG));     \
        if (j < cols)                                                                    \
            STORE_PART_##SFX(row + j, elu(LOAD_PART_##SFX(row + j, cols - j) +           \
                                          LOAD_PART_##SFX(b + j, cols - j), DEG), cols - j); \
        NEXT_BIAS_ROW(rep, brow, repeat, period);                                        \
    }

#define LOAD_f32 load
#define STORE_f32 store
#define LOAD_PART_f32 load_part
#define STORE_PART_f32 store_part
#define LOAD_bf16 load_bf16
#define STORE_bf16 store_bf16
#define LOAD_PART_bf16 load_part_bf16
#define STORE_PART_bf16 store_part_bf16

void torchrl_sc_bias_elu_f32(float *restrict h, const float *restrict bias, int64_t rows, int64_t cols,
                             int64_t repeat, int64_t period) {
    typedef float T;
    BIAS_ELU_BODY(f32, 6)
}

void torchrl_sc_bias_elu_bf16(uint16_t *restrict h, const uint16_t *restrict bias, int64_t rows, int64_t cols,
                              int64_t repeat, int64_t period) {
    typedef uint16_t T;
    BIAS_ELU_BODY(bf16, 4)
}

/* ------------------------------------------------------------------ critic, first layer */
/* out[i, :] = act(base[i % period, :] + sum_t x[i, t] * wt[t, :]): a first layer whose
 * input is [shared part, x] where the shared part's product (plus bias) is `base` [period,
 * cols], computed once for all groups of `period` rows, and x [rows, k] is small (the
 * actions): its product is a few multiply-adds per output, done here instead of a
 * separate matrix product whose [rows, cols] result would be written and read back. */
#define FIRST_LAYER_BODY(SFX, ACT, DEG)                                                      \
    int64_t brow = 0;                                                                    \
    for (int64_t i = 0; i < rows; ++i) {                                                 \
        const float *restrict b = base + brow * cols;                                    \
        const float *restrict xi = x + i * k;                                            \
        T *restrict o = out + i * cols;                                                  \
        int64_t j = 0;                                                                   \
        for (; j + VL <= cols; j += VL) {                                                \
            vf v = load(b + j);                                                          \
            for (int64_t t = 0; t < k; ++t)                                              \
                v += xi[t] * load(wt + t * cols + j);                                    \
            STORE_##SFX(o + j, activate(v, ACT, DEG));                                   \
        }                                                                                \
        if (j < cols) {                                                                  \
            vf v = load_part(b + j, cols - j);                                           \
            for (int64_t t = 0; t < k; ++t)                                              \
                v += xi[t] * load_part(wt + t * cols + j, cols - j);                     \
            STORE_PART_##SFX(o + j, activate(v, ACT, DEG), cols - j);                    \
        }                                                                                \
        if (++brow == period)                                                            \
            brow = 0;                                                                    \
    }

void torchrl_sc_first_layer_f32(float *restrict out, const float *restrict base, int64_t period,
                                const float *restrict x, int64_t k, const float *restrict wt, int64_t rows,
                                int64_t cols, int act) {
    typedef float T;
    DISPATCH_ACT(act, A, FIRST_LAYER_BODY(f32, A, 6))
}

void torchrl_sc_first_layer_bf16(uint16_t *restrict out, const float *restrict base, int64_t period,
                                 const float *restrict x, int64_t k, const float *restrict wt, int64_t rows,
                                 int64_t cols, int act) {
    typedef uint16_t T;
    DISPATCH_ACT(act, A, FIRST_LAYER_BODY(bf16, A, 4))
}

/* ------------------------------------------------------------------ critic, last layers */
/* The last hidden layer and a one-output linear layer: out[i] = out_bias + sum_j
 * elu(n(h[i, j] + bias[i % period, j])) * weight[j], without storing the activations (they
 * are read, never written), accumulated in float32. n is the identity, or with NORM a
 * LayerNorm over the row, (v - mean) / sqrt(var + eps) * ln_w + ln_b with the biased
 * variance of two passes like torch.nn.LayerNorm (the authors' critic: Linear -> LayerNorm
 * -> ELU -> Linear(., 1)); the row is 300 floats, so its three reads come from L1. bias is
 * one vector (period 1) or a [period, cols] matrix repeated over groups of rows (the part
 * of the product that the authors' critic's state stream gives, the same for every actor).
 * bias, ln_w, ln_b and weight are float32 for either storage of h. */
#define BIAS_ELU_DOT_BODY(SFX, DEG, NORM)                                                \
    const int64_t full = cols / VL * VL, tail = cols - full;                             \
    int64_t brow = 0;                                                                    \
    for (int64_t i = 0; i < rows; ++i) {                                                 \
        const T *restrict row = h + i * cols;                                            \
        const float *restrict b = bias + brow * cols;                                    \
        float mean = 0.0f, inv = 1.0f;                                                   \
        if (NORM) {                                                                      \
            vf s = tail ? LOAD_PART_##SFX(row + full, tail) + load_part(b + full, tail) : splat(0.0f); \
            for (int64_t j = 0; j < full; j += VL)                                       \
                s += LOAD_##SFX(row + j) + load(b + j);                                  \
            mean = hsum(s) / (float)cols;                                                \
            vf sq = splat(0.0f);                                                         \
            if (tail) { /* the padding's (0 - mean) must not count */                    \
                const vf d = select(lanes_below(tail), LOAD_PART_##SFX(row + full, tail) + \
                                    load_part(b + full, tail) - mean, splat(0.0f));      \
                sq = d * d;                                                              \
            }                                                                            \
            for (int64_t j = 0; j < full; j += VL) {                                     \
                const vf d = LOAD_##SFX(row + j) + load(b + j) - mean;                   \
                sq += d * d;                                                             \
            }                                                                            \
            inv = 1.0f / __builtin_sqrtf(hsum(sq) / (float)cols + eps);                  \
        }                                                                                \
        vf acc = splat(0.0f);                                                            \
        for (int64_t j = 0; j < full; j += VL) {                                         \
            vf v = LOAD_##SFX(row + j) + load(b + j);                                    \
            if (NORM)                                                                    \
                v = (v - mean) * inv * load(ln_w + j) + load(ln_b + j);                  \
            acc += elu(v, DEG) * load(weight + j);                                       \
        }                                                                                \
        if (tail) { /* the padding gives elu(0) * 0 = 0 (zero ln_w, ln_b and weight) */  \
            vf v = LOAD_PART_##SFX(row + full, tail) + load_part(b + full, tail);        \
            if (NORM)                                                                    \
                v = (v - mean) * inv * load_part(ln_w + full, tail) + load_part(ln_b + full, tail); \
            acc += elu(v, DEG) * load_part(weight + full, tail);                         \
        }                                                                                \
        out[i] = out_bias + hsum(acc);                                                   \
        if (++brow == period)                                                            \
            brow = 0;                                                                    \
    }

void torchrl_sc_bias_elu_dot_f32(const float *restrict h, const float *restrict bias, int64_t period, int64_t rows,
                                 int64_t cols, const float *restrict ln_w, const float *restrict ln_b, float eps,
                                 const float *restrict weight, float out_bias, float *restrict out) {
    typedef float T;
    if (ln_w != NULL) {
        BIAS_ELU_DOT_BODY(f32, 6, 1)
    } else {
        BIAS_ELU_DOT_BODY(f32, 6, 0)
    }
}

void torchrl_sc_bias_elu_dot_bf16(const uint16_t *restrict h, const float *restrict bias, int64_t period,
                                  int64_t rows, int64_t cols, const float *restrict ln_w,
                                  const float *restrict ln_b, float eps, const float *restrict weight,
                                  float out_bias, float *restrict out) {
    typedef uint16_t T;
    if (ln_w != NULL) {
        BIAS_ELU_DOT_BODY(bf16, 4, 1)
    } else {
        BIAS_ELU_DOT_BODY(bf16, 4, 0)
    }
}

/* ------------------------------------------------------------------ ELU backward */
/* g *= elu'(z) from the output y = elu(z): 1 where y > 0, y + 1 otherwise (e^z), in place */
void torchrl_sc_elu_backward_f32(float *restrict g, const float *restrict y, int64_t n) {
    int64_t j = 0;
    for (; j + VL <= n; j += VL) {
        const vf out = load(y + j);
        store(g + j, load(g + j) * select(out > 0.0f, splat(1.0f), out + 1.0f));
    }
    if (j < n) {
        const vf out = load_part(y + j, n - j);
        store_part(g + j, load_part(g + j, n - j) * select(out > 0.0f, splat(1.0f), out + 1.0f), n - j);
    }
}

/* ------------------------------------------------------------------ LayerNorm (+ tanh) */
/* ------------------------------------------------------------------ stacked MLPs */
/* A register block: rb rows times nb 16-float vectors of one layer's outputs (rb * nb <=
 * 16 accumulators), each input element broadcast against a row of the packed (transposed)
 * weight. Called with constant rb / nb so that the loops unroll and the accumulators stay
 * in registers. */
static INLINE void gemm_block(const int rb, const int nb, const float *restrict in, int64_t in_stride, int64_t k,
                              const float *restrict wt, int64_t wt_stride, const float *restrict bias,
                              float *restrict out, int64_t out_stride) {
    vf acc[16];
    for (int r = 0; r < rb; ++r)
        for (int v = 0; v < nb; ++v)
            acc[r * nb + v] = load(bias + v * VL);
    for (int64_t t = 0; t < k; ++t) {
        vf w[4];
        for (int v = 0; v < nb; ++v)
            w[v] = load(wt + t * wt_stride + v * VL);
        for (int r = 0; r < rb; ++r) {
            const float s = in[r * in_stride + t];
            for (int v = 0; v < nb; ++v)
                acc[r * nb + v] += s * w[v];
        }
    }
    for (int r = 0; r < rb; ++r)
        for (int v = 0; v < nb; ++v)
            store(out + r * out_stride + v * VL, acc[r * nb + v]);
}

enum { ROWS = 16 }; /* rows per block of the stacked MLPs */
/* register blocks: WIDE_NB vectors x 4 rows, and NARROW_RB rows x 1 vector, 16 of the 32
 * registers with AVX-512, 8 of the 16 with AVX2 / SSE (more spill) */
#if defined(__AVX512F__) || defined(__aarch64__)
enum { WIDE_NB = 4, NARROW_RB = 16 };
#else
enum { WIDE_NB = 2, NARROW_RB = 8 };
#endif

/* out [rb, np] = in [rb, k] @ wt [k, np] + bias [np] for rb <= ROWS rows: 4 x WIDE_NB
 * blocks, then (for the last, narrower part: the actions) NARROW_RB x 1 blocks, which keep
 * that many independent accumulation chains where a 4 x 1 block would wait on the
 * multiply-add latency. */
static void linear_rows(int64_t rb, const float *restrict in, int64_t in_stride, int64_t k, const float *restrict wt,
                        int64_t np, const float *restrict bias, float *restrict out) {
    int64_t n0 = 0;
    for (; n0 + WIDE_NB * VL <= np; n0 += WIDE_NB * VL) {
        int64_t r = 0;
        for (; r + 4 <= rb; r += 4)
            gemm_block(4, WIDE_NB, in + r * in_stride, in_stride, k, wt + n0, np, bias + n0, out + r * np + n0, np);
        for (; r < rb; ++r)
            gemm_block(1, WIDE_NB, in + r * in_stride, in_stride, k, wt + n0, np, bias + n0, out + r * np + n0, np);
    }
    for (; n0 < np; n0 += VL) {
        int64_t r = 0;
        for (; r + NARROW_RB <= rb; r += NARROW_RB)
            gemm_block(NARROW_RB, 1, in + r * in_stride, in_stride, k, wt + n0, np, bias + n0, out + r * np + n0, np);
        for (; r + 4 <= rb; r += 4)
            gemm_block(4, 1, in + r * in_stride, in_stride, k, wt + n0, np, bias + n0, out + r * np + n0, np);
        for (; r < rb; ++r)
            gemm_block(1, 1, in + r * in_stride, in_stride, k, wt + n0, np, bias + n0, out + r * np + n0, np);
    }
}

/* row r < rb (<= ROWS) of h (stride `stride`) = act(LayerNorm(row) * w + b) (two-pass
 * biased variance, like torch.nn.LayerNorm): the statistics of all rows first, so that the
 * rows' reduction chains overlap. */
static INLINE void layer_norm_rows(float *restrict h, int64_t rb, int64_t stride, int64_t cols,
                                   const float *restrict w, const float *restrict b, float eps, const int act) {
    float mean[ROWS], inv[ROWS];
    const int64_t full = cols / VL * VL, tail = cols - full;
    for (int64_t r = 0; r < rb; ++r) {
        const float *restrict row = h + r * stride;
        vf acc = tail ? load_part(row + full, tail) : splat(0.0f);
        for (int64_t j = 0; j < full; j += VL)
            acc += load(row + j);
        mean[r] = hsum(acc) / (float)cols;
    }
    for (int64_t r = 0; r < rb; ++r) {
        const float *restrict row = h + r * stride;
        vf sq = splat(0.0f);
        if (tail) { /* the padding's (0 - mean) must not count */
            vf d = select(lanes_below(tail), load_part(row + full, tail) - mean[r], splat(0.0f));
            sq = d * d;
        }
        for (int64_t j = 0; j < full; j += VL) {
            vf d = load(row + j) - mean[r];
            sq += d * d;
        }
        inv[r] = 1.0f / __builtin_sqrtf(hsum(sq) / (float)cols + eps);
    }
    for (int64_t r = 0; r < rb; ++r) {
        float *restrict row = h + r * stride;
        for (int64_t j = 0; j < full; j += VL)
            store(row + j, activate((load(row + j) - mean[r]) * inv[r] * load(w + j) + load(b + j), act, 6));
        if (tail)
            store_part(row + full, activate((load_part(row + full, tail) - mean[r]) * inv[r] * load_part(w + full, tail) +
                                            load_part(b + full, tail), act, 6), tail);
    }
}

/* Row i of the [rows, cols] activations belongs to network i / repeat: LayerNorm with that
 * network's affine, then tanh when apply_tanh. */
void torchrl_sc_layer_norm_tanh_f32(float *restrict h, const float *restrict weight, const float *restrict bias,
                                    int64_t rows, int64_t cols, int64_t repeat, float eps, int apply_tanh) {
    DISPATCH_ACT(apply_tanh ? ACT_TANH : ACT_NONE, A,
                 for (int64_t start = 0, stop; start < rows; start = stop) { /* blocks within one network */
                     const int64_t net = start / repeat, net_end = (net + 1) * repeat;
                     stop = start + ROWS < net_end ? start + ROWS : net_end;
                     stop = stop < rows ? stop : rows;
                     layer_norm_rows(h + start * cols, stop - start, cols, cols, weight + net * cols,
                                     bias + net * cols, eps, A);
                 })
}

/* packed layer widths are multiples of 16 floats (of every VL; native.py relies on it) */
static INLINE int64_t padded(int64_t n) { return (n + 15) / 16 * 16; }

/* Packed weights of a stack of MLPs: for each network g, for each layer l, the weight
 * weight[l] [nets, dims[l+1], dims[l]] transposed to [dims[l], np] (np = dims[l+1] rounded
 * up to 16, zero padding) and then the bias [np] (bias[l] [nets, dims[l+1]] or NULL: zero).
 * `packed` holds nets * sum_l (dims[l] + 1) * np floats and must be zeroed by the caller. */
void torchrl_sc_mlp_pack_f32(float *restrict packed, int64_t nets, int64_t layers, const int64_t *dims,
                             const float *const *weight, const float *const *bias) {
    for (int64_t g = 0; g < nets; ++g)
        for (int64_t l = 0; l < layers; ++l) {
            const int64_t k = dims[l], n = dims[l + 1], np = padded(n);
            const float *restrict w = weight[l] + g * n * k;
            for (int64_t o = 0; o < n; ++o)
                for (int64_t t = 0; t < k; ++t)
                    packed[t * np + o] = w[o * k + t];
            if (bias[l] != NULL)
                memcpy(packed + k * np, bias[l] + g * n, (size_t)n * sizeof(float));
            packed += (k + 1) * np;
        }
}

/* Every network of a stack of MLPs on its own inputs: out[g] = f_g(x[g]) for g < nets,
 * f_g = layers of Linear (packed by torchrl_sc_mlp_pack_f32), then LayerNorm with the
 * affine ln_weight[l] / ln_bias[l] [nets, dims[l+1]] (NULL: none) and epsilon eps[l], then
 * activation act[l] (ACT_*). x's rows are x + g * x_net_stride + r * x_row_stride
 * (x_net_stride = 0: one input shared by every network); out is [nets, rows, dims[layers]].
 * The rows go through all layers in blocks of ROWS, the activations staying in a few KB of
 * cache. Returns 0, or -1 if the activation buffers could not be allocated. */
int torchrl_sc_mlp_f32(const float *restrict x, int64_t x_net_stride, int64_t x_row_stride, float *restrict out,
                       int64_t nets, int64_t rows, int64_t layers, const int64_t *dims, const float *restrict packed,
                       const float *const *ln_weight, const float *const *ln_bias, const float *eps,
                       const int32_t *act) {
    int64_t per_net = 0, widest = 0;
    for (int64_t l = 0; l < layers; ++l) {
        const int64_t np = padded(dims[l + 1]);
        per_net += (dims[l] + 1) * np;
        widest = np > widest ? np : widest;
    }
    float *scratch = calloc((size_t)(2 * ROWS * widest), sizeof(float));
    if (scratch == NULL)
        return -1;
    float *act_buf[2] = {scratch, scratch + ROWS * widest};
    const int64_t out_dim = dims[layers];
    for (int64_t g = 0; g < nets; ++g) {
        const float *net = packed + g * per_net;
        for (int64_t r0 = 0; r0 < rows; r0 += ROWS) {
            const int64_t rb = rows - r0 < ROWS ? rows - r0 : ROWS;
            const float *in = x + g * x_net_stride + r0 * x_row_stride;
            int64_t in_stride = x_row_stride;
            const float *wl = net;
            for (int64_t l = 0; l < layers; ++l) {
                const int64_t k = dims[l], n = dims[l + 1], np = padded(n);
                float *h = act_buf[l & 1];
                linear_rows(rb, in, in_stride, k, wl, np, wl + k * np, h);
                wl += (k + 1) * np;
                if (ln_weight[l] != NULL)
                    DISPATCH_ACT(act[l], A, layer_norm_rows(h, rb, np, n, ln_weight[l] + g * n, ln_bias[l] + g * n,
                                                            eps[l], A))
                else if (act[l] != ACT_NONE) /* activation(0) = 0 keeps the padding zero */
                    DISPATCH_ACT(act[l], A, for (int64_t j = 0; j < rb * np; j += VL)
                                     store(h + j, activate(load(h + j), A, 6)))
                in = h;
                in_stride = np;
            }
            for (int64_t r = 0; r < rb; ++r)
                memcpy(out + (g * rows + r0 + r) * out_dim, in + r * in_stride, (size_t)out_dim * sizeof(float));
        }
    }
    free(scratch);
    return 0;
}
