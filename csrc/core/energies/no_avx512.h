// Included first by the element loops that call libm's atan2 (stretching, bending): compiles
// the rest of the file without the AVX-512 registers. With them, vector code leaves the upper
// halves of ymm16-31 set, which vzeroupper does not clear, and every call of glibc's
// SSE-encoded atan2 wrapper then pays the SSE/AVX transition penalty (measured: about 40% of
// the 64x64 assembly time). The instructions stay AVX2/FMA when the build targets them.
#if defined(__AVX512F__) && defined(__GNUC__) && !defined(__clang__)
#pragma GCC target("no-avx512f")
#endif
