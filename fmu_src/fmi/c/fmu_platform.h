/*
 * fmu_platform.h -- everything OS- or compiler-specific of the native FMUs'
 * sources, in one place (no other file of sources/ tests a platform macro).
 *
 * Include it FIRST in every .c file (and first in a unity all.c, through the
 * wrapper): on glibc its feature-test macro must precede every system header.
 *
 *  - FMU_PRINTF_FORMAT(fmt, first): printf format checking on a declaration.
 *    mingw-w64 checks the plain `printf` archetype against Microsoft's printf
 *    (%zu flagged); this header selects mingw's own C99 printf family
 *    (__USE_MINGW_ANSI_STDIO), which __MINGW_PRINTF_FORMAT (gnu_printf) names.
 *  - fmu_thread_cpu_time(): seconds of CPU time of the calling thread, for
 *    timing a step (differences only).  POSIX: clock_gettime
 *    (CLOCK_THREAD_CPUTIME_ID), ns resolution.  Windows: the thread's CPU
 *    time (GetThreadTimes) ticks every 15.6 ms, so a millisecond step reads 0;
 *    QueryPerformanceCounter instead (sub-microsecond; elapsed time of the
 *    thread, which equals its CPU time unless it is preempted).  Elsewhere:
 *    clock() (process CPU time on POSIX, wall time under MSVC).
 *  - Symbol export: the FMI headers' FMI2_Export / FMI3_Export
 *    (__declspec(dllexport) on Windows, default visibility elsewhere) marks
 *    the API; everything else stays internal: static in a unity build, and
 *    -fvisibility=hidden in the project's own builds (fmu_src/fmi/platforms.py).
 *    A Windows DLL with any dllexport exports only those.
 */
#ifndef FMU_PLATFORM_H
#define FMU_PLATFORM_H

#if !defined(_WIN32) && !defined(__APPLE__) && !defined(_POSIX_C_SOURCE)
/* clock_gettime under -std=c99 on glibc; macOS (>= 10.12) and the BSDs
 * declare it without, and _POSIX_C_SOURCE would hide other things there */
#define _POSIX_C_SOURCE 199309L
#endif

#if defined(__MINGW32__) && !defined(__USE_MINGW_ANSI_STDIO)
/* mingw's own C99 printf family (%zu, %g as glibc prints it), linked
 * statically, instead of msvcrt.dll's, which predates C99 */
#define __USE_MINGW_ANSI_STDIO 1
#endif

#if defined(_WIN32)
#ifndef WIN32_LEAN_AND_MEAN
#define WIN32_LEAN_AND_MEAN
#endif
#ifndef NOMINMAX
#define NOMINMAX
#endif
#include <windows.h>
#else
#include <time.h>
#endif

#if defined(__MINGW32__)
#include <stdio.h> /* __MINGW_PRINTF_FORMAT */
#endif
#if defined(__MINGW32__) && defined(__MINGW_PRINTF_FORMAT)
#define FMU_PRINTF_FORMAT(fmt, first) __attribute__((format(__MINGW_PRINTF_FORMAT, fmt, first)))
#elif defined(__GNUC__)
#define FMU_PRINTF_FORMAT(fmt, first) __attribute__((format(printf, fmt, first)))
#else
#define FMU_PRINTF_FORMAT(fmt, first)
#endif

static inline double fmu_thread_cpu_time(void) {
#if defined(_WIN32)
    LARGE_INTEGER count, frequency;
    if (QueryPerformanceFrequency(&frequency) && QueryPerformanceCounter(&count) && frequency.QuadPart > 0)
        return (double)count.QuadPart / (double)frequency.QuadPart;
    return 0.0;
#else
#if defined(CLOCK_THREAD_CPUTIME_ID)
    struct timespec ts;
    if (clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts) == 0) return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
#endif
    return (double)clock() / (double)CLOCKS_PER_SEC;
#endif
}

#endif /* FMU_PLATFORM_H */
