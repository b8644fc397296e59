/* The fp32 rollout of one chunk of samples in one call (ss_rollout), for a planner worker.
 *
 * Torch's ops ran each step as a dozen calls, each a pass over a [rows, h] block and each a
 * few microseconds of dispatch: the k = 9 first layers (too thin for MKL's GEMM kernels, which
 * ran them at ~60 % of its rate), four ReLUs, the bias copies, the two heads, the state update.
 * Here each net's first layer is one pass with its ReLU (ss_layer0), the 200 x 200 layers run
 * on torch's own sgemm (MKL) without a bias, and each head adds the last layer's bias and ReLU
 * as it reads it (ss_vhead; ss_dhead with the state update), so a step is two GEMMs and four
 * light passes, all on blocks that stay in the core's cache.
 * Built at first use with the machine's own flags (rollout_kernels.py); the AVX2/FMA paths are
 * register-blocked by hand, the others are plain loops a compiler vectorises.
 * All arrays are fp32, row-major; strides are in floats.
 */
#include <stddef.h>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define SS_AVX2 1
#else
#define SS_AVX2 0
#endif

#define SS_MAXK 16

int ss_kernel_isa(void) { return SS_AVX2; }

/* out[r, :] = relu(b + sum_k x[r, k] W[k, :]), x[r] = (s[r, 0..ns), u[r, 0..nu)), W [ns+nu, h]. */
void ss_layer0(long n, const float *s, long lds, long ns, const float *u, long ldu, long nu,
               const float *W, const float *b, float *out, long ldo, long h)
{
    const long k = ns + nu;
    long r = 0;
#if SS_AVX2
    if (k <= SS_MAXK && h % 8 == 0) {
        const __m256 zero = _mm256_setzero_ps();
        for (; r + 4 <= n; r += 4) {
            float xk[4][SS_MAXK];
            for (int i = 0; i < 4; i++) {
                for (long j = 0; j < ns; j++) xk[i][j] = s[(r + i) * lds + j];
                for (long j = 0; j < nu; j++) xk[i][ns + j] = u[(r + i) * ldu + j];
            }
            long c = 0;
            for (; c + 16 <= h; c += 16) {
                __m256 b0 = _mm256_loadu_ps(b + c), b1 = _mm256_loadu_ps(b + c + 8);
                __m256 a00 = b0, a01 = b1, a10 = b0, a11 = b1, a20 = b0, a21 = b1, a30 = b0, a31 = b1;
                for (long q = 0; q < k; q++) {
                    __m256 w0 = _mm256_loadu_ps(W + q * h + c), w1 = _mm256_loadu_ps(W + q * h + c + 8);
                    __m256 x0 = _mm256_broadcast_ss(&xk[0][q]), x1 = _mm256_broadcast_ss(&xk[1][q]);
                    a00 = _mm256_fmadd_ps(x0, w0, a00); a01 = _mm256_fmadd_ps(x0, w1, a01);
                    a10 = _mm256_fmadd_ps(x1, w0, a10); a11 = _mm256_fmadd_ps(x1, w1, a11);
                    __m256 x2 = _mm256_broadcast_ss(&xk[2][q]), x3 = _mm256_broadcast_ss(&xk[3][q]);
                    a20 = _mm256_fmadd_ps(x2, w0, a20); a21 = _mm256_fmadd_ps(x2, w1, a21);
                    a30 = _mm256_fmadd_ps(x3, w0, a30); a31 = _mm256_fmadd_ps(x3, w1, a31);
                }
                float *o = out + r * ldo + c;
                _mm256_storeu_ps(o, _mm256_max_ps(a00, zero)); _mm256_storeu_ps(o + 8, _mm256_max_ps(a01, zero));
                o += ldo;
                _mm256_storeu_ps(o, _mm256_max_ps(a10, zero)); _mm256_storeu_ps(o + 8, _mm256_max_ps(a11, zero));
                o += ldo;
                _mm256_storeu_ps(o, _mm256_max_ps(a20, zero)); _mm256_storeu_ps(o + 8, _mm256_max_ps(a21, zero));
                o += ldo;
                _mm256_storeu_ps(o, _mm256_max_ps(a30, zero)); _mm256_storeu_ps(o + 8, _mm256_max_ps(a31, zero));
            }
            for (; c < h; c += 8) {
                __m256 b0 = _mm256_loadu_ps(b + c);
                __m256 a0 = b0, a1 = b0, a2 = b0, a3 = b0;
                for (long q = 0; q < k; q++) {
                    __m256 w0 = _mm256_loadu_ps(W + q * h + c);
                    a0 = _mm256_fmadd_ps(_mm256_broadcast_ss(&xk[0][q]), w0, a0);
                    a1 = _mm256_fmadd_ps(_mm256_broadcast_ss(&xk[1][q]), w0, a1);
                    a2 = _mm256_fmadd_ps(_mm256_broadcast_ss(&xk[2][q]), w0, a2);
                    a3 = _mm256_fmadd_ps(_mm256_broadcast_ss(&xk[3][q]), w0, a3);
                }
                float *o = out + r * ldo + c;
                _mm256_storeu_ps(o, _mm256_max_ps(a0, zero));
                _mm256_storeu_ps(o + ldo, _mm256_max_ps(a1, zero));
                _mm256_storeu_ps(o + 2 * ldo, _mm256_max_ps(a2, zero));
                _mm256_storeu_ps(o + 3 * ldo, _mm256_max_ps(a3, zero));
            }
        }
    }
#endif
    for (; r < n; r++) {
        float *o = out + r * ldo;
        for (long c = 0; c < h; c++) o[c] = b[c];
        for (long q = 0; q < k; q++) {
            const float xq = q < ns ? s[r * lds + q] : u[r * ldu + (q - ns)];
            const float *w = W + q * h;
            for (long c = 0; c < h; c++) o[c] += xq * w[c];
        }
        for (long c = 0; c < h; c++) o[c] = o[c] > 0.0f ? o[c] : 0.0f;
    }
}

#if SS_AVX2
static inline float ss_hsum(__m256 v)
{
    __m128 x = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    x = _mm_add_ps(x, _mm_movehl_ps(x, x));
    x = _mm_add_ss(x, _mm_movehdup_ps(x));
    return _mm_cvtss_f32(x);
}
#endif

static const float *ss_zeros(long h, float *buf)
{
    for (long c = 0; c < h; c++) buf[c] = 0.0f;
    return buf;
}

/* score[r] += sum_c relu(H[r, c] + bh[c]) w[c] (bh NULL: no bias). */
void ss_vhead(long n, const float *H, long ldh, long h, const float *bh, const float *w, float *score)
{
    float zb[h > 0 ? h : 1];
    if (bh == NULL) bh = ss_zeros(h, zb);
    long r = 0;
#if SS_AVX2
    if (h % 8 == 0) {
        const __m256 zero = _mm256_setzero_ps();
        for (; r + 4 <= n; r += 4) {
            const float *h0 = H + r * ldh, *h1 = h0 + ldh, *h2 = h1 + ldh, *h3 = h2 + ldh;
            __m256 a0 = zero, a1 = zero, a2 = zero, a3 = zero;
            for (long c = 0; c < h; c += 8) {
                __m256 wc = _mm256_loadu_ps(w + c), bc = _mm256_loadu_ps(bh + c);
                a0 = _mm256_fmadd_ps(_mm256_max_ps(_mm256_add_ps(_mm256_loadu_ps(h0 + c), bc), zero), wc, a0);
                a1 = _mm256_fmadd_ps(_mm256_max_ps(_mm256_add_ps(_mm256_loadu_ps(h1 + c), bc), zero), wc, a1);
                a2 = _mm256_fmadd_ps(_mm256_max_ps(_mm256_add_ps(_mm256_loadu_ps(h2 + c), bc), zero), wc, a2);
                a3 = _mm256_fmadd_ps(_mm256_max_ps(_mm256_add_ps(_mm256_loadu_ps(h3 + c), bc), zero), wc, a3);
            }
            score[r] += ss_hsum(a0);
            score[r + 1] += ss_hsum(a1);
            score[r + 2] += ss_hsum(a2);
            score[r + 3] += ss_hsum(a3);
        }
    }
#endif
    for (; r < n; r++) {
        const float *hr = H + r * ldh;
        float acc = 0.0f;
        for (long c = 0; c < h; c++) {
            const float v = hr[c] + bh[c];
            acc += (v > 0.0f ? v : 0.0f) * w[c];
        }
        score[r] += acc;
    }
}

/* s[r, i] += b[i] + sum_c relu(H[r, c] + bh[c]) W[i, c] for i < m (m <= 8; W [m, h]; bh NULL: no bias). */
void ss_dhead(long n, const float *H, long ldh, long h, const float *bh, const float *W, const float *b, long m,
              float *s, long lds)
{
    float zb[h > 0 ? h : 1];
    if (bh == NULL) bh = ss_zeros(h, zb);
    long r = 0;
#if SS_AVX2
    if (h % 8 == 0 && m == 8 && lds >= 8) {
        /* m = 8 (the caller pads W and b with zero rows): one vector of 8 sums per row */
        const __m256 zero = _mm256_setzero_ps();
        const __m256 bias = _mm256_loadu_ps(b);
        for (; r < n; r++) {
            const float *hr = H + r * ldh;
            __m256 a0 = zero, a1 = zero, a2 = zero, a3 = zero, a4 = zero, a5 = zero, a6 = zero, a7 = zero;
            for (long c = 0; c < h; c += 8) {
                __m256 x = _mm256_max_ps(_mm256_add_ps(_mm256_loadu_ps(hr + c), _mm256_loadu_ps(bh + c)), zero);
                a0 = _mm256_fmadd_ps(x, _mm256_loadu_ps(W + c), a0);
                a1 = _mm256_fmadd_ps(x, _mm256_loadu_ps(W + h + c), a1);
                a2 = _mm256_fmadd_ps(x, _mm256_loadu_ps(W + 2 * h + c), a2);
                a3 = _mm256_fmadd_ps(x, _mm256_loadu_ps(W + 3 * h + c), a3);
                a4 = _mm256_fmadd_ps(x, _mm256_loadu_ps(W + 4 * h + c), a4);
                a5 = _mm256_fmadd_ps(x, _mm256_loadu_ps(W + 5 * h + c), a5);
                a6 = _mm256_fmadd_ps(x, _mm256_loadu_ps(W + 6 * h + c), a6);
                a7 = _mm256_fmadd_ps(x, _mm256_loadu_ps(W + 7 * h + c), a7);
            }
            /* eight horizontal sums at once: pairs, quads, then the two 128-bit halves */
            __m256 t0 = _mm256_hadd_ps(a0, a1), t1 = _mm256_hadd_ps(a2, a3);
            __m256 t2 = _mm256_hadd_ps(a4, a5), t3 = _mm256_hadd_ps(a6, a7);
            t0 = _mm256_hadd_ps(t0, t1);
            t2 = _mm256_hadd_ps(t2, t3);
            __m256 sum = _mm256_add_ps(_mm256_permute2f128_ps(t0, t2, 0x20), _mm256_permute2f128_ps(t0, t2, 0x31));
            float *sr = s + r * lds;
            _mm256_storeu_ps(sr, _mm256_add_ps(_mm256_loadu_ps(sr), _mm256_add_ps(sum, bias)));
        }
    }
#endif
    for (; r < n; r++) {
        const float *hr = H + r * ldh;
        for (long i = 0; i < m; i++) {
            const float *w = W + i * h;
            float acc = b[i];
            for (long c = 0; c < h; c++) {
                const float v = hr[c] + bh[c];
                acc += (v > 0.0f ? v : 0.0f) * w[c];
            }
            s[r * lds + i] += acc;
        }
    }
}

/* Fortran BLAS sgemm (LP64), as MKL exports it: C = alpha op(A) op(B) + beta C, column-major. */
typedef void (*ss_sgemm_t)(const char *, const char *, const int *, const int *, const int *, const float *,
                           const float *, const int *, const float *, const int *, const float *, float *,
                           const int *);

/* out[n, h] = in[n, k] W[k, h] (row-major, W stored [in, out]): out^T = W^T in^T in column-major. */
static void ss_gemm(ss_sgemm_t gemm, long n, long k, long h, const float *in, const float *W, float *out)
{
    const int m_ = (int)h, n_ = (int)n, k_ = (int)k;
    const float one = 1.0f, zero = 0.0f;
    gemm("N", "N", &m_, &n_, &k_, &one, W, &m_, in, &k_, &zero, out, &m_);
}

/* in place: H = relu(H + b) */
static void ss_bias_relu(long n, long h, float *H, const float *b)
{
    for (long r = 0; r < n; r++) {
        float *hr = H + r * h;
        for (long c = 0; c < h; c++) {
            const float v = hr[c] + b[c];
            hr[c] = v > 0.0f ? v : 0.0f;
        }
    }
}

/* One chunk's whole rollout, one call instead of a dozen torch ops per step: n rows, `horizon`
 * steps, nets of `layers` hidden layers of widths hs[0..layers).
 * s [n, 8]: the state, padded with a zero column; u [horizon][n][2], step stride ldu_step;
 * wv/bv, wd/bd: per-layer weights and biases (layer 0 [9, hs[0]], layer i [hs[i-1], hs[i]]);
 * wv_out [hs[-1]]; wd_out [8, hs[-1]] and bd_out [8] (the eighth row zero); a, b2: scratch of
 * n * max(hs) floats each; score [n] (added to); states (or NULL) [horizon][n][nd], step stride
 * lds_step, filled with s[:, dims] after each step's update. MPPI (no states) skips the last
 * step's dynamics net, whose output nothing reads. */
void ss_rollout(ss_sgemm_t gemm, long n, long horizon, long layers, const long *hs, float *s, const float *u,
                long ldu_step, const float *const *wv, const float *const *bv, const float *wv_out,
                const float *const *wd, const float *const *bd, const float *wd_out, const float *bd_out,
                float *a, float *b2, float *score, float *states, long lds_step, const long *dims, long nd)
{
    const long hl = hs[layers - 1];
    for (long t = 0; t < horizon; t++) {
        const float *ut = u + t * ldu_step;
        for (int net = 0; net < 2; net++) {
            if (net == 1 && t == horizon - 1 && states == NULL) break;
            const float *const *W = net == 0 ? wv : wd;
            const float *const *B = net == 0 ? bv : bd;
            ss_layer0(n, s, 8, 7, ut, 2, 2, W[0], B[0], a, hs[0], hs[0]);
            float *cur = a, *nxt = b2;
            for (long i = 1; i < layers; i++) {
                ss_gemm(gemm, n, hs[i - 1], hs[i], cur, W[i], nxt);
                float *tmp = cur; cur = nxt; nxt = tmp;
                if (i < layers - 1) ss_bias_relu(n, hs[i], cur, B[i]);
            }
            /* the last hidden layer's bias and ReLU are the head's (layer 0 has its own) */
            const float *bh = layers > 1 ? B[layers - 1] : NULL;
            if (net == 0) ss_vhead(n, cur, hl, hl, bh, wv_out, score);
            else ss_dhead(n, cur, hl, hl, bh, wd_out, bd_out, 8, s, 8);
        }
        if (states != NULL) {
            float *st = states + t * lds_step;
            for (long r = 0; r < n; r++)
                for (long j = 0; j < nd; j++) st[r * nd + j] = s[r * 8 + dims[j]];
        }
    }
}
