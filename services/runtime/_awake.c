/* Keep a CPU from halting between a realtime loop's periods: one idle-priority spinning thread per CPU.
 *
 * On a virtual machine an idle vCPU executes HLT and the host may run other work on the physical
 * core; the next timer interrupt then waits for the host to schedule the vCPU again, and the code
 * that runs finds its caches cold. A thread at SCHED_IDLE that spins (with the CPU's pause hint)
 * keeps the vCPU running: any other thread, SCHED_OTHER included, preempts it at once, so it only
 * ever uses time nobody wants. This is the user-space stand-in for the kernel's `idle=poll` /
 * cpuidle-haltpoll. Plain pthreads: no Python, no GIL.
 *
 *   awake_start(cpu, &err)  a handle, or NULL with err = the errno of what failed
 *   awake_stop(handle)      stop, join, free
 *
 * The thread is created at SCHED_OTHER on its CPU (never inheriting the creator's policy, which may
 * be SCHED_FIFO: a FIFO spinner would freeze the CPU) and spins only once it is SCHED_IDLE.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdlib.h>
#include <time.h>

typedef struct {
    pthread_t thread;
    atomic_int stop;
    atomic_int state; /* 0 starting, 1 spinning, -errno: could not become SCHED_IDLE (not spinning) */
} awake_t;

static inline void relax(void)
{
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#elif defined(__aarch64__)
    __asm__ volatile("yield");
#endif
}

static void *spin(void *arg)
{
    awake_t *a = arg;
    struct sched_param param = {0};
    if (sched_setscheduler(0, SCHED_IDLE, &param) != 0 || sched_getscheduler(0) != SCHED_IDLE) {
        atomic_store(&a->state, -(errno ? errno : EPERM)); /* never spin at any other policy */
        return NULL;
    }
    atomic_store(&a->state, 1);
    while (!atomic_load_explicit(&a->stop, memory_order_relaxed)) relax();
    return NULL;
}

void *awake_start(int cpu, int *err)
{
    awake_t *a = calloc(1, sizeof *a);
    if (a == NULL) { *err = ENOMEM; return NULL; }
    pthread_attr_t attr;
    struct sched_param param = {0};
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(cpu, &set);
    /* created at SCHED_OTHER on its CPU (explicitly: never the creator's policy, which may be FIFO),
     * then it makes itself SCHED_IDLE (pthread attributes cannot say SCHED_IDLE) */
    int e = pthread_attr_init(&attr);
    if (!e) e = pthread_attr_setinheritsched(&attr, PTHREAD_EXPLICIT_SCHED);
    if (!e) e = pthread_attr_setschedpolicy(&attr, SCHED_OTHER);
    if (!e) e = pthread_attr_setschedparam(&attr, &param);
    if (!e) e = pthread_attr_setaffinity_np(&attr, sizeof set, &set);
    if (!e) e = pthread_create(&a->thread, &attr, spin, a);
    pthread_attr_destroy(&attr);
    if (e) {
        free(a);
        *err = e;
        return NULL;
    }
    struct timespec ms = {0, 1000000};
    for (int i = 0; i < 2000 && atomic_load(&a->state) == 0; i++) nanosleep(&ms, NULL);
    int state = atomic_load(&a->state);
    if (state != 1) {
        atomic_store(&a->stop, 1);
        pthread_join(a->thread, NULL);
        free(a);
        *err = state < 0 ? -state : ETIMEDOUT;
        return NULL;
    }
    *err = 0;
    return a;
}

void awake_stop(void *handle)
{
    awake_t *a = handle;
    atomic_store(&a->stop, 1);
    pthread_join(a->thread, NULL);
    free(a);
}
