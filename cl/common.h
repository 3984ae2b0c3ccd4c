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
typedef double real_t;
typedef double2 real2_t;
typedef double4 real4_t;
#define REAL_C(x) (x)
#define REAL_MAX DBL_MAX
#else
typedef float real_t;
typedef float2 real2_t;
typedef float4 real4_t;
#define REAL_C(x) (x##f)
#define REAL_MAX FLT_MAX
#endif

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

#endif
