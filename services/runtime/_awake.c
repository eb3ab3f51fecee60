/* services.runtime._awake — keep a CPU from halting between a realtime loop's periods: one
 * idle-priority spinning thread per CPU. Built when the project is installed (setup.py).
 *
 * On a virtual machine an idle vCPU executes HLT and the host may run other work on the physical
 * core; the next timer interrupt then waits for the host to schedule the vCPU again, and the code
 * that runs finds its caches cold. A thread at SCHED_IDLE that spins (with the CPU's pause hint)
 * keeps the vCPU running: any other thread, SCHED_OTHER included, preempts it at once, so it only
 * ever uses time nobody wants. This is the user-space stand-in for the kernel's `idle=poll` /
 * cpuidle-haltpoll. The spinner is plain pthreads: no Python, no GIL.
 *
 *   start(cpu)    a handle (an int), or OSError with the errno of what failed
 *   stop(handle)  stop, join, free
 *
 * The thread is created at SCHED_OTHER on its CPU (never inheriting the creator's policy, which may
 * be SCHED_FIFO: a FIFO spinner would freeze the CPU) and spins only once it is SCHED_IDLE.
 */
#define _GNU_SOURCE
#define PY_SSIZE_T_CLEAN
#include <Python.h>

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

static awake_t *awake_start(int cpu, int *err)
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

static void awake_stop(awake_t *a)
{
    atomic_store(&a->stop, 1);
    pthread_join(a->thread, NULL);
    free(a);
}

/* -- the module ---------------------------------------------------------------------------- */

static PyObject *py_start(PyObject *self, PyObject *arg)
{
    long v = PyLong_AsLong(arg);
    if (v == -1 && PyErr_Occurred()) return NULL;
    if (v < 0 || v >= CPU_SETSIZE) return PyErr_Format(PyExc_ValueError, "no CPU %ld", v);
    int cpu = (int)v;
    int err = 0;
    awake_t *a;
    Py_BEGIN_ALLOW_THREADS
    a = awake_start(cpu, &err);
    Py_END_ALLOW_THREADS
    if (a == NULL) {
        errno = err;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    return PyLong_FromVoidPtr(a);
}

static PyObject *py_stop(PyObject *self, PyObject *arg)
{
    awake_t *a = PyLong_AsVoidPtr(arg);
    if (a == NULL) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "not a handle from start()");
        return NULL;
    }
    Py_BEGIN_ALLOW_THREADS
    awake_stop(a);
    Py_END_ALLOW_THREADS
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"start", py_start, METH_O, "start(cpu) -> handle: an idle-priority spinner on that CPU (OSError: why not)"},
    {"stop", py_stop, METH_O, "stop(handle): stop and join the spinner start() returned"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_awake", "Idle-priority spinners (see _awake.c).", -1,
                                    methods};

PyMODINIT_FUNC PyInit__awake(void) { return PyModule_Create(&module); }
