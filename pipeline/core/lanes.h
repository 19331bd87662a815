/*
 * Lanes: OP_LANES independent problems (frames) solved side by side in one call, every quantity an
 * array over the lanes, every lane loop straight-line (conditions are selects, never branches), so
 * the compiler turns each loop into vector instructions (SSE2: two lanes per instruction, AVX2: four).
 * Why: one frame of the pose stage is a chain of dependent square roots and divisions that leaves
 * most of the core idle; four frames fill it.  Results are bit for bit those of the one-frame code:
 * the same operations in the same order (ISO C99 does not contract a * b + c into an FMA), so the
 * lanes are a faster schedule of the same arithmetic, not a second method.
 *
 * Vectorising sqrt needs -fno-math-errno (setup.py passes it); without it the code is still correct,
 * only scalar.  On x86-64 with GCC (or Clang >= 18) and glibc, OP_LANES_CLONES builds a function
 * twice (baseline SSE2 and x86-64-v3: AVX2, FMA) and picks one at load time from the CPU; elsewhere
 * (or with -DOP_NO_CLONES) it is empty and the lanes are built for the compiler's target alone.
 * Under Clang every core file says `STDC FP_CONTRACT OFF`: Clang contracts by default wherever FMA
 * exists (any aarch64, x86-64-v3), and then the lanes and the one-frame code would round differently.
 */
#ifndef OP_LANES_H
#define OP_LANES_H

#define OP_LANES 4

/* any C library header: glibc's defines __GLIBC__ (target_clones needs its IFUNC support; musl has none) */
#include <limits.h>

/* not Clang before 18: it names the dispatcher "f.ifunc", so a caller in another file finds no "f"
 * (undefined reference), its resolver never picks "arch=x86-64-v3", and it rejects
 * __builtin_cpu_supports("x86-64-v3"); there the lanes are built for the compiler's target alone */
#if defined(__GNUC__) && (!defined(__clang__) || __clang_major__ >= 18) && defined(__x86_64__) && \
    defined(__ELF__) && defined(__GLIBC__) && !defined(OP_NO_CLONES)
#define OP_LANES_CLONED 1
#define OP_LANES_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define OP_LANES_CLONED 0
#define OP_LANES_CLONES
#endif

/* the steps inside a cloned function: always inlined, so that they are built for its target too */
#if defined(__GNUC__)
#define OP_LANES_INLINE inline __attribute__((always_inline))
#else
#define OP_LANES_INLINE inline
#endif

#endif
