/*
 * LD_PRELOAD shim for Debian's user-mode-linux 6.1 on hosts whose XSAVE area is larger than
 * 832 bytes (AVX-512 or AMX). UML saves a guest thread's FPU state with
 * PTRACE_{GET,SET}REGSET(NT_X86_XSTATE) through an 832-byte buffer, but the host kernel only
 * accepts a SETREGSET of exactly the full XSAVE size and answers EFAULT otherwise, so the guest's
 * init dies with "userspace - ptrace set fp regs failed, errno = 14". (Fixed upstream in later
 * UML kernels, which size the buffer from the host.)
 *
 * The shim bounces those two requests through a full-size buffer: GET copies the first
 * iov_len bytes back; SET reads the tracee's current full state, overlays the caller's bytes
 * and header bits for the features that fit in the caller's buffer, and writes the full size.
 * Every other ptrace request goes to libc unchanged. The bounce buffer remembers whose stopped
 * state it holds, so the usual GET ... SET pair of one guest trap costs no third call; any
 * request that resumes that tracee forgets it.
 */
#define _GNU_SOURCE
#include <cpuid.h>
#include <dlfcn.h>
#include <elf.h>
#include <errno.h>
#include <stdarg.h>
#include <stdint.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

#define XSTATE_MAX (64 * 1024)
#define XSTATE_BV_OFFSET 512

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

/* UML calls ptrace from one host thread; a static buffer keeps 11 KB off its small stacks. */
static unsigned char full[XSTATE_MAX] __attribute__((aligned(64)));
/* Tracee whose current state `full` holds (0: none), and its size. */
static pid_t full_pid;
static size_t full_len;

static ptrace_fn real_ptrace(void) {
    static ptrace_fn fn;
    if (!fn)
        fn = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    return fn;
}

/*
 * Bit mask of the XSAVE features whose standard-format area lies within the first len bytes.
 * Cached: CPUID traps to the hypervisor in a VM, and 60 of them per guest trap cost ~300 us.
 */
static uint64_t features_within(size_t len) {
    static size_t cached_len;
    static uint64_t cached_mask;
    if (len == cached_len)
        return cached_mask;
    uint64_t mask = 0;
    if (len >= 512)
        mask |= 3; /* x87 and SSE live in the legacy area */
    for (unsigned i = 2; i < 63; i++) {
        unsigned eax, ebx, ecx, edx;
        if (!__get_cpuid_count(0xd, i, &eax, &ebx, &ecx, &edx))
            break;
        if (eax != 0 && (ecx & 1) == 0 && (size_t)ebx + eax <= len)
            mask |= 1ull << i;
    }
    cached_len = len;
    cached_mask = mask;
    return mask;
}

static long get_full(pid_t pid, size_t *got) {
    struct iovec iov = {full, sizeof full};
    full_pid = 0;
    long r = real_ptrace()(PTRACE_GETREGSET, pid, (void *)(uintptr_t)NT_X86_XSTATE, &iov);
    *got = iov.iov_len;
    if (r == 0) {
        full_pid = pid;
        full_len = iov.iov_len;
    }
    return r;
}

static int resumes(int request) {
    switch (request) {
    case PTRACE_CONT:
    case PTRACE_SYSCALL:
    case PTRACE_SINGLESTEP:
    case PTRACE_SYSEMU:
    case PTRACE_SYSEMU_SINGLESTEP:
    case PTRACE_DETACH:
    case PTRACE_KILL:
        return 1;
    default:
        return 0;
    }
}

long ptrace(enum __ptrace_request request, ...) {
    va_list ap;
    va_start(ap, request);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);

    int xstate = (uintptr_t)addr == NT_X86_XSTATE;
    if (xstate && request == PTRACE_GETREGSET) {
        struct iovec *iov = data;
        size_t got;
        long r = get_full(pid, &got);
        if (r != 0)
            return r;
        size_t n = iov->iov_len < got ? iov->iov_len : got;
        memcpy(iov->iov_base, full, n);
        iov->iov_len = n;
        return 0;
    }
    if (xstate && request == PTRACE_SETREGSET) {
        struct iovec *iov = data;
        size_t got = full_len;
        if (full_pid != pid) {
            long r = get_full(pid, &got);
            if (r != 0)
                return r;
        }
        if (iov->iov_len >= got || iov->iov_len < XSTATE_BV_OFFSET + 8) {
            full_pid = 0;
            return real_ptrace()(request, pid, addr, data);
        }
        uint64_t own = features_within(iov->iov_len), theirs, cur;
        memcpy(&cur, full + XSTATE_BV_OFFSET, 8);
        memcpy(&theirs, (unsigned char *)iov->iov_base + XSTATE_BV_OFFSET, 8);
        memcpy(full, iov->iov_base, iov->iov_len);
        uint64_t bv = (theirs & own) | (cur & ~own);
        memcpy(full + XSTATE_BV_OFFSET, &bv, 8);
        struct iovec whole = {full, got};
        long r = real_ptrace()(request, pid, addr, &whole);
        if (r != 0)
            full_pid = 0;
        return r;
    }
    if (resumes(request) && pid == full_pid)
        full_pid = 0;
    return real_ptrace()(request, pid, addr, data);
}
