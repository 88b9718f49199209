/* Fused element-wise kernels for the population's no-gradient forward passes:
 *   bias + ELU (alpha = 1), in place, for the critic's hidden layers;
 *   LayerNorm + per-network affine + tanh, in place, for the actors' hidden layers.
 *
 * torchrl_sc/native.py compiles this file with the system C compiler on first use and
 * calls it through ctypes; nothing here depends on Python or PyTorch headers. The loops
 * are written so that the compiler vectorises them (no calls, no branches in the body):
 * one pass over the activations instead of the four element-wise passes (bias, clamp,
 * exp, max) that the PyTorch ops need.
 *
 * Row i of the [rows, cols] activations gets bias row (i / repeat) % period:
 *   period = 1                 one bias vector for all rows (nn.Linear);
 *   repeat = 1, period = P     a [P, cols] matrix repeated over groups of P rows (the
 *                              first layer's state part, shared by every actor);
 *   repeat = B, period = m     one bias vector per stacked network of B rows (TD3's twins).
 */
#include <stdint.h>
#include <string.h>

/* e^x for x <= 0, as 2^n * e^r with n = round(x / ln2) and r = x - n ln2 in
 * [-ln2/2, ln2/2], e^r by a Taylor polynomial of the given degree: 6 gives a relative
 * error of ~1e-7 (float32), 4 gives ~4e-5 (enough for bfloat16's 4e-3). One fused
 * multiply-add computes r: its error, n * 2e-9, only matters where e^x < 2^-100. x is
 * clamped to -87 (e^-87 ~ 1.6e-38, the smallest normal float's order). */
static inline float exp_nonpositive_deg(float x, int degree) {
    const float magic = 12582912.0f; /* 1.5 * 2^23: adding it rounds to an integer */
    x = x < -87.0f ? -87.0f : x;
    float t = x * 1.44269504088896341f + magic;
    float n = t - magic;
    int32_t ti;
    memcpy(&ti, &t, sizeof ti);
    float r = x - n * 0.693147180559945309f;
    float p;
    if (degree >= 6) {
        p = 1.0f / 720.0f;
        p = p * r + 1.0f / 120.0f;
        p = p * r + 1.0f / 24.0f;
    } else {
        p = 1.0f / 24.0f;
    }
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    int32_t bits = (ti - 0x4B400000 + 127) << 23; /* 2^n from t's mantissa, which holds n */
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

static inline float exp_nonpositive(float x) { return exp_nonpositive_deg(x, 6); }

static inline float elu1(float z) {
    float e = exp_nonpositive(z < 0.0f ? z : 0.0f) - 1.0f;
    return z > 0.0f ? z : e;
}

static inline float elu1_bf16(float z) {
    float e = exp_nonpositive_deg(z < 0.0f ? z : 0.0f, 4) - 1.0f;
    return z > 0.0f ? z : e;
}

static inline float bf16_to_f32(uint16_t v) {
    uint32_t u = (uint32_t)v << 16;
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

/* tanh with a relative error of ~1e-7: (1 - e^-2|y|) / (1 + e^-2|y|), and an odd
 * Taylor polynomial below |y| = 1/16 where that quotient would cancel. */
static inline float tanh1(float y) {
    float a = __builtin_fabsf(y);
    float t = exp_nonpositive(-2.0f * a);
    float big = (1.0f - t) / (1.0f + t);
    float y2 = a * a;
    float small = a * (1.0f + y2 * (-1.0f / 3.0f + y2 * (2.0f / 15.0f + y2 * (-17.0f / 315.0f))));
    return __builtin_copysignf(a < 0.0625f ? small : big, y);
}

/* round to nearest even (the activations are finite: no NaN handling needed) */
static inline uint16_t f32_to_bf16(float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    u += 0x7FFFu + ((u >> 16) & 1u);
    return (uint16_t)(u >> 16);
}

int torchrl_sc_abi_version(void) { return 4; }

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

/* h[i, :] = elu(h[i, :] + bias[brow, :]) for float (T = float) or bfloat16 (T = uint16_t)
 * storage; the arithmetic is float32 either way. */
#define BIAS_ELU_BODY(T, LOAD, STORE, ELU)                       \
    int64_t rep = 0, brow = 0;                                   \
    for (int64_t i = 0; i < rows; ++i) {                         \
        T *restrict row = h + i * cols;                          \
        const T *restrict b = bias + brow * cols;                \
        for (int64_t j = 0; j < cols; ++j)                       \
            row[j] = STORE(ELU(LOAD(row[j]) + LOAD(b[j])));      \
        NEXT_BIAS_ROW(rep, brow, repeat, period);                \
    }

static inline float as_f32(float v) { return v; }

void torchrl_sc_bias_elu_f32(float *restrict h, const float *restrict bias, int64_t rows, int64_t cols,
                             int64_t repeat, int64_t period) {
    BIAS_ELU_BODY(float, as_f32, as_f32, elu1)
}

void torchrl_sc_bias_elu_bf16(uint16_t *restrict h, const uint16_t *restrict bias, int64_t rows, int64_t cols,
                              int64_t repeat, int64_t period) {
    BIAS_ELU_BODY(uint16_t, bf16_to_f32, f32_to_bf16, elu1_bf16)
}

/* Sum of 16 partial sums as a tree (a serial chain of 16 dependent adds would cost more
 * than the rest of a 64-wide row). */
static inline float sum16(float *a) {
    for (int s = 8; s > 0; s >>= 1)
        for (int l = 0; l < s; ++l)
            a[l] += a[l + s];
    return a[0];
}

/* The last hidden layer and a one-output linear layer: out[i] = out_bias + sum_j
 * elu(h[i, j] + bias[j]) * weight[j], without storing the activations (they are read
 * once, never written). 16 partial sums per row, accumulated in float32. */
#define BIAS_ELU_DOT_BODY(LOAD, ELU)                                  \
    for (int64_t i = 0; i < rows; ++i) {                              \
        float acc[16] = {0};                                          \
        int64_t j = 0;                                                \
        for (; j + 16 <= cols; j += 16)                               \
            for (int l = 0; l < 16; ++l)                              \
                acc[l] += ELU(LOAD(h[i * cols + j + l]) + LOAD(bias[j + l])) * LOAD(weight[j + l]); \
        for (int64_t t = j; t < cols; ++t)                            \
            acc[t - j] += ELU(LOAD(h[i * cols + t]) + LOAD(bias[t])) * LOAD(weight[t]); \
        out[i] = out_bias + sum16(acc);                               \
    }

void torchrl_sc_bias_elu_dot_f32(const float *restrict h, const float *restrict bias, int64_t rows, int64_t cols,
                                 const float *restrict weight, float out_bias, float *restrict out) {
    BIAS_ELU_DOT_BODY(as_f32, elu1)
}

void torchrl_sc_bias_elu_dot_bf16(const uint16_t *restrict h, const uint16_t *restrict bias, int64_t rows,
                                  int64_t cols, const uint16_t *restrict weight, float out_bias,
                                  float *restrict out) {
    BIAS_ELU_DOT_BODY(bf16_to_f32, elu1_bf16)
}

/* Row i of the [rows, cols] activations belongs to network i / repeat: y = LayerNorm(x)
 * (two-pass biased variance, like torch.nn.LayerNorm) * weight[net] + bias[net], then
 * tanh when apply_tanh, as a second pass over the whole block (a long loop vectorises
 * better than one 64-wide row at a time). The row sums use 16 partial accumulators. */
void torchrl_sc_layer_norm_tanh_f32(float *restrict h, const float *restrict weight, const float *restrict bias,
                                    int64_t rows, int64_t cols, int64_t repeat, float eps, int apply_tanh) {
    enum { L = 16 };
    int64_t rep = 0, net = 0, one = 1 << 30;
    for (int64_t i = 0; i < rows; ++i) {
        float *restrict row = h + i * cols;
        const float *restrict w = weight + net * cols;
        const float *restrict b = bias + net * cols;
        float acc[L] = {0};
        int64_t j = 0;
        for (; j + L <= cols; j += L)
            for (int l = 0; l < L; ++l)
                acc[l] += row[j + l];
        for (int64_t t = j; t < cols; ++t)
            acc[t - j] += row[t];
        float mean = sum16(acc) / (float)cols;
        float sq[L] = {0};
        for (j = 0; j + L <= cols; j += L)
            for (int l = 0; l < L; ++l) {
                float d = row[j + l] - mean;
                sq[l] += d * d;
            }
        for (int64_t t = j; t < cols; ++t) {
            float d = row[t] - mean;
            sq[t - j] += d * d;
        }
        float inv = 1.0f / __builtin_sqrtf(sum16(sq) / (float)cols + eps);
        for (j = 0; j < cols; ++j)
            row[j] = (row[j] - mean) * inv * w[j] + b[j];
        NEXT_BIAS_ROW(rep, net, repeat, one);
    }
    if (apply_tanh) {
        int64_t n = rows * cols;
        for (int64_t j = 0; j < n; ++j)
            h[j] = tanh1(h[j]);
    }
}
