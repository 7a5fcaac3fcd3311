/*
 * LD_PRELOAD shim for linux.uml (Debian user-mode-linux 6.1) on hosts with large XSAVE state.
 *
 * The host kernel only accepts PTRACE_SETREGSET/NT_X86_XSTATE with a buffer of exactly the
 * host's full user xstate size (with AMX tile data that is ~11 KiB).  UML 6.1 sizes its buffer
 * for the legacy+AVX(-512) area only (2696 bytes) and therefore gets EFAULT when it starts its
 * first user-space process, which kills init.
 *
 * This shim forwards every ptrace() call to libc.  The first time a SETREGSET of NT_X86_XSTATE
 * fails with EFAULT it asks the kernel for the real size (GETREGSET into a big buffer); from
 * then on such calls with a shorter buffer go straight to a zero-padded copy of the right size.
 * The XSAVE header (inside the first 576 bytes) is the caller's, so components beyond the
 * caller's buffer are marked "init" in xstate_bv and the zero padding is never interpreted as
 * register contents.  On hosts without the mismatch the shim is a plain pass-through.
 *
 * A static buffer is used on purpose: the call happens on a small UML kernel stack and UML
 * replaces malloc() with its own allocator once booted.  UML issues these calls from its single
 * kernel context, so no locking is needed.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <elf.h>
#include <errno.h>
#include <stdarg.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

#define SHIM_BUF_SIZE (64 * 1024)

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

static ptrace_fn real_ptrace;
static size_t host_xstate_size;
static unsigned char pad_buf[SHIM_BUF_SIZE] __attribute__((aligned(64)));

__attribute__((constructor)) static void shim_init(void)
{
	real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
}

static int is_xstate_set(enum __ptrace_request request, void *addr, void *data)
{
	return request == PTRACE_SETREGSET && (unsigned long)addr == NT_X86_XSTATE && data != NULL;
}

static long set_padded(pid_t pid, const struct iovec *iov)
{
	struct iovec probe;
	struct iovec padded;

	if (host_xstate_size == 0) {
		probe.iov_base = pad_buf;
		probe.iov_len = sizeof(pad_buf);
		if (real_ptrace(PTRACE_GETREGSET, pid, (void *)NT_X86_XSTATE, &probe) != 0)
			return -1;
		host_xstate_size = probe.iov_len;
	}
	if (host_xstate_size <= iov->iov_len || host_xstate_size > sizeof(pad_buf)) {
		errno = EFAULT;
		return -1;
	}
	memset(pad_buf, 0, host_xstate_size);
	memcpy(pad_buf, iov->iov_base, iov->iov_len);
	padded.iov_base = pad_buf;
	padded.iov_len = host_xstate_size;
	return real_ptrace(PTRACE_SETREGSET, pid, (void *)NT_X86_XSTATE, &padded);
}

long ptrace(enum __ptrace_request request, ...)
{
	va_list ap;
	pid_t pid;
	void *addr;
	void *data;
	long ret;

	va_start(ap, request);
	pid = va_arg(ap, pid_t);
	addr = va_arg(ap, void *);
	data = va_arg(ap, void *);
	va_end(ap);

	if (is_xstate_set(request, addr, data)
	    && ((const struct iovec *)data)->iov_len < host_xstate_size)
		return set_padded(pid, (const struct iovec *)data);

	ret = real_ptrace(request, pid, addr, data);
	if (ret == -1 && errno == EFAULT && host_xstate_size == 0
	    && is_xstate_set(request, addr, data))
		ret = set_padded(pid, (const struct iovec *)data);
	return ret;
}
