/* Shared definitions for every volsplat-cl kernel family (OpenCL C 1.2).
 *
 * The host builds each program with -D specialisations:
 *   REAL_IS_DOUBLE  real_t is double (needs cl_khr_fp64; the host checks the extension first)
 *   otherwise       real_t is float
 * Nothing here uses float atomics, so every kernel runs on devices that lack them.
 */
#ifndef VOLSPLAT_COMMON_H
#define VOLSPLAT_COMMON_H

#ifdef REAL_IS_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define REAL_NAME double  /* for vector type names: CAT(REAL_NAME, 8) -> double8 */
typedef double real_t;
typedef double2 real2_t;
typedef double4 real4_t;
#define REAL_C(x) (x)
#define REAL_MAX DBL_MAX
#else
#define REAL_NAME float
typedef float real_t;
typedef float2 real2_t;
typedef float4 real4_t;
#define REAL_C(x) (x##f)
#define REAL_MAX FLT_MAX
#endif

/* Token pasting after macro expansion (CAT(float, VW) -> float8). */
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)

/* Ceil-divide for launch arithmetic done inside kernels. */
#define CEIL_DIV(a, b) (((a) + (b) - 1) / (b))

/* Kahan-compensated accumulation: sums of 1e6 terms keep ~1 ulp in fp32.
 * (Programs are never built with -cl-fast-relaxed-math, so the compiler keeps it.) */
typedef struct { real_t sum; real_t comp; } kahan_t;

inline void kahan_add(kahan_t *acc, real_t x) {
    real_t y = x - acc->comp;
    real_t t = acc->sum + y;
    acc->comp = (t - acc->sum) - y;
    acc->sum = t;
}

/* Vector loads and stores element by element, multiply-add as a * b + c (contracted into one
 * fused instruction: FP_CONTRACT is on). pip's PoCL 3.0 keeps its builtin library out of line,
 * so there every vloadN, vstoreN, fma and mad is a function call and the register blocks around
 * it spill to the stack: its sparse-convolution kernels ran 8-13x slower than PoCL 3.1's. Other
 * compilers fuse the element accesses into the same vector moves. N is 1, 2, 4, 8 or 16; the
 * element offset is N * i, as vloadN's; the stored value is evaluated once. */
#pragma OPENCL FP_CONTRACT ON
#define VEC_E1(p, o) (p)[o]
#define VEC_E2(p, o) (p)[o], (p)[(o) + 1]
#define VEC_E4(p, o) VEC_E2(p, o), VEC_E2(p, (o) + 2)
#define VEC_E8(p, o) VEC_E4(p, o), VEC_E4(p, (o) + 4)
#define VEC_E16(p, o) VEC_E8(p, o), VEC_E8(p, (o) + 8)
#define VEC_S1(v, p, o) (p)[o] = (v);
#define VEC_S2(v, p, o) (p)[o] = (v).s0; (p)[(o) + 1] = (v).s1;
#define VEC_S4(v, p, o) VEC_S2((v).lo, p, o) VEC_S2((v).hi, p, (o) + 2)
#define VEC_S8(v, p, o) VEC_S4((v).lo, p, o) VEC_S4((v).hi, p, (o) + 4)
#define VEC_S16(v, p, o) VEC_S8((v).lo, p, o) VEC_S8((v).hi, p, (o) + 8)
#define VEC_LOAD(T, N, i, p) ((T)(CAT(VEC_E, N)(p, (size_t)(N) * (i))))
#define VEC_STORE(T, N, v, i, p) \
    do { const T vec_value_ = (v); CAT(VEC_S, N)(vec_value_, p, (size_t)(N) * (i)) } while (0)
#define MUL_ADD(a, b, c) ((a) * (b) + (c))
/* select(a, b, c) as the ternary operator (OpenCL C 6.3: the same per-lane choice, inline). */
#define SELECT(a, b, c) ((c) ? (b) : (a))
/* isfinite, inline: x - x is 0 for finite x, NaN for an infinity or a NaN (no fast-math builds) */
#define IS_FINITE(x) ((x) - (x) == 0)
/* Memory hints, for rows read in an order no hardware prefetcher can guess and for outputs a
 * kernel writes once and never reads back. Both are clang builtins (PoCL, Intel's runtime,
 * Oclgrind build OpenCL C with clang to machine code); other compilers, and clang's SPIR-V
 * targets (rusticl: its SPIR-V writer rejects llvm.prefetch), get a plain store and no prefetch.
 * A streaming store skips the cache: the line is not read first, and it does not push out what
 * the kernel still gathers from. STORE_STREAMING(v, p) needs p aligned to sizeof(v). */
#if defined(__has_builtin) && !defined(__SPIR__) && !defined(__SPIR32__) && !defined(__SPIR64__) \
    && !defined(__SPIRV__)
#if __has_builtin(__builtin_prefetch)
#define PREFETCH_LINE(p) __builtin_prefetch(p)
#endif
#if __has_builtin(__builtin_nontemporal_store)
#define STORE_STREAMING(v, p) __builtin_nontemporal_store((v), (p))
#endif
#endif
#ifndef PREFETCH_LINE
#define PREFETCH_LINE(p) ((void)0)
#endif
#ifndef STORE_STREAMING
#define STORE_STREAMING(v, p) (*(p) = (v))
#endif
#define CACHE_LINE_BYTES 64
#define MIN_OF(a, b) ((a) < (b) ? (a) : (b))
#define MAX_OF(a, b) ((a) > (b) ? (a) : (b))

#endif
