/* libhd_stub.c -- a double of the OpenHaptics HD API subset hapbridge calls.
 *
 * Built into a shared library by build.py and loaded by the Omni driver exactly
 * as it loads the vendor's libHD.so (ctypes.CDLL(library_path)). It behaves like
 * the device in the ways the driver depends on:
 *
 *  - a real servo thread (pthread) ticking at the scheduler rate (1 kHz by
 *    default) to absolute deadlines with clock_nanosleep(CLOCK_MONOTONIC,
 *    TIMER_ABSTIME), calling every scheduled callback once per tick in priority
 *    order, counting ticks and missed deadlines;
 *  - frames: hdBeginFrame snapshots the device state, gets inside a frame read
 *    the snapshot, HD_CURRENT_FORCE set inside a frame is applied at the
 *    outermost hdEndFrame (one frame per device per tick, nesting allowed);
 *  - a 3-DOF point-mass stylus (mass, viscous damping, mechanical stops at the
 *    workspace box, a hand force), integrated in the servo thread after the
 *    callbacks of each tick; positions in mm and velocities in mm/s at the API;
 *  - up to 4 device configurations ("Default Device" plus stub_add_device /
 *    LIBHD_STUB_DEVICES), each its own stylus, limits and faults, on the one
 *    scheduler; the current device is per thread (our choice, see t_current);
 *  - an error stack per thread read by hdGetError (HDErrorInfo by value);
 *  - HD_EXCEEDED_MAX_FORCE when a frame's force exceeds the nominal maximum
 *    (unless HD_MAX_FORCE_CLAMPING is enabled); the force is then zeroed;
 *  - injected faults (stub_inject_error): HD_COMM_ERROR and HD_DEVICE_FAULT are
 *    conditions of the device that last until stub_clear_errors() or
 *    stub_reset() and zero the motor force; any other code fails the next
 *    device call once (the frame's force is then zeroed).
 *
 * What it does not model: kinematics (joint angles, transform, Jacobian), motor
 * heating, force ramping. Asking for those parameters gives HD_INVALID_ENUM.
 * The types and constants are the vendor's (see libhd_stub.h); the code is ours.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "libhd_stub.h"

#define EXPORT __attribute__((visibility("default")))

#define MAX_CALLBACKS 32
#define ERROR_STACK 32
#define DURATION_RING 65536
#define SUBSTEPS 4

/* ---- devices (guarded by g_mu) -------------------------------------------- */

#define MAX_DEVICES 4

typedef struct {
    char name[64];                 /* configuration name ("" = unused slot) */
    char model[64];
    char serial[32];
    double nominal_max_force_n;
    double nominal_max_stiffness_n_per_mm;
    double nominal_max_damping_ns_per_mm;
    double continuous_force_n;
    double workspace_half_m;
    int initialized;               /* a handle is open on it */
    int force_output;              /* HD_FORCE_OUTPUT */
    int max_force_clamping;        /* HD_MAX_FORCE_CLAMPING */
    int force_ramping;
    int software_force_limit;
    int calibration_needed;
    double mass_kg;
    double damping_ns_per_m;
    double x_m[3], v_m_s[3];
    double applied_n[3];           /* force the motors exert now */
    double hand_n[3];              /* force of the simulated hand */
    double gimbal_rad[3];
    int buttons;
    int inkwell;
    HDerror fault_persistent;      /* HD_COMM_ERROR / HD_DEVICE_FAULT or 0 */
    HDerror fault_once;            /* fails the next hdEndFrame, then clears */
    unsigned long long frame_done_tick;
} device_t;

static pthread_mutex_t g_mu = PTHREAD_MUTEX_INITIALIZER;
static device_t g_dev[MAX_DEVICES];
static int g_sel;                  /* the device stub_* controls act on */

/* ---- scheduler (guarded by g_sched_mu, recursive) ----------------------- */

typedef struct {
    HDSchedulerCallback cb;
    void *data;
    HDushort priority;
    HDSchedulerHandle handle;
    int sync;
    volatile int done;
} slot_t;

static pthread_mutex_t g_sched_mu = PTHREAD_RECURSIVE_MUTEX_INITIALIZER_NP;
static pthread_mutex_t g_sync_mu = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t g_sync_cv = PTHREAD_COND_INITIALIZER;
static slot_t g_slots[MAX_CALLBACKS];
static int g_nslots;
static HDSchedulerHandle g_next_handle = 1;

static pthread_t g_thread;
static volatile int g_running;
static volatile int g_stop;
static volatile int g_stalled;
static volatile unsigned long g_rate_hz = 1000;
static volatile double g_instant_rate_hz;
static volatile unsigned long long g_tick;
static volatile unsigned long long g_missed;

static uint32_t g_durations_ns[DURATION_RING];
static volatile unsigned long long g_ncalls;

/* ---- call counters ------------------------------------------------------- */

static volatile long n_init, n_disable_device, n_start, n_stop, n_schedule_async,
    n_schedule_sync, n_unschedule, n_begin, n_end, n_enable, n_disable;

/* ---- per-thread error stack and frame ------------------------------------ */

static __thread HDErrorInfo t_errors[ERROR_STACK];
/* The current device is per thread in this double (hdInitDevice and
 * hdMakeCurrentDevice set it for the calling thread; hdBeginFrame makes its
 * device current). Whether libHD's is per thread is not confirmed; the driver
 * does not depend on it (see drivers/omni/device.py). */
static __thread HHD t_current = HD_INVALID_HANDLE;
static __thread int t_nerrors;
static __thread int t_is_servo;
static __thread int t_depth;
static __thread double t_snap_pos_mm[3], t_snap_vel_mm_s[3], t_snap_gimbal[3];
static __thread int t_snap_buttons, t_snap_inkwell;
static __thread double t_pending_n[3];

static void push_error(HDerror code, int internal)
{
    if (t_nerrors < ERROR_STACK) {  /* a full stack drops the newest, like a bounded queue */
        t_errors[t_nerrors].errorCode = code;
        t_errors[t_nerrors].internalErrorCode = internal;
        t_errors[t_nerrors].hHD = t_current;
        t_nerrors++;
    }
}

static void zero3(double *v) { v[0] = v[1] = v[2] = 0.0; }

static void device_defaults(device_t *d, int index)
{
    memset(d, 0, sizeof *d);
    if (index == 0) snprintf(d->name, sizeof d->name, "%s", "Default Device");
    snprintf(d->model, sizeof d->model, "%s", "PHANTOM Omni");
    snprintf(d->serial, sizeof d->serial, "STUB-%05d", index + 1);
    d->nominal_max_force_n = 3.3;
    d->nominal_max_stiffness_n_per_mm = 0.7;
    d->nominal_max_damping_ns_per_mm = 0.005;
    d->continuous_force_n = 0.88;
    d->workspace_half_m = 0.10;
    d->force_output = 1;
    d->software_force_limit = 1;
    d->mass_kg = 0.045;
    d->damping_ns_per_m = 0.2;
    d->frame_done_tick = (unsigned long long)-1;
}

static void set_defaults(void)
{
    for (int i = 0; i < MAX_DEVICES; i++) device_defaults(&g_dev[i], i);
    g_sel = 0;
}

/* Adds a device configuration (as PHANToMConfiguration / Touch_Setup would);
 * returns its index, the existing index for a known name, or -1 when full. */
static int add_device_locked(const char *name)
{
    for (int i = 0; i < MAX_DEVICES; i++)
        if (g_dev[i].name[0] && strcmp(g_dev[i].name, name) == 0) return i;
    for (int i = 1; i < MAX_DEVICES; i++)
        if (!g_dev[i].name[0]) {
            snprintf(g_dev[i].name, sizeof g_dev[i].name, "%s", name);
            return i;
        }
    return -1;
}

static int find_device_locked(const char *name)
{
    if (!name || strcmp(name, "Default PHANToM") == 0) return 0;
    for (int i = 0; i < MAX_DEVICES; i++)
        if (g_dev[i].name[0] && strcmp(g_dev[i].name, name) == 0) return i;
    return -1;
}

static device_t *dev_of(HHD h)
{
    if (h == HD_INVALID_HANDLE || h < 1 || h > MAX_DEVICES) return NULL;
    device_t *d = &g_dev[h - 1];
    return d->initialized ? d : NULL;
}

__attribute__((constructor)) static void stub_load(void)
{
    set_defaults();
    const char *hand = getenv("LIBHD_STUB_HAND_FORCE");
    if (hand) {
        double f[3] = {0.0, 0.0, 0.0};
        if (sscanf(hand, "%lf,%lf,%lf", &f[0], &f[1], &f[2]) >= 1)
            for (int i = 0; i < 3; i++) g_dev[0].hand_n[i] = isfinite(f[i]) ? f[i] : 0.0;
    }
    const char *model = getenv("LIBHD_STUB_MODEL");
    if (model && *model) snprintf(g_dev[0].model, sizeof g_dev[0].model, "%s", model);
    const char *names = getenv("LIBHD_STUB_DEVICES");
    if (names && *names) {
        char buf[256];
        snprintf(buf, sizeof buf, "%s", names);
        char *save = NULL;
        for (char *tok = strtok_r(buf, ",", &save); tok; tok = strtok_r(NULL, ",", &save))
            if (*tok) add_device_locked(tok);
    }
}

/* The fault a frame must report now (0 if none); consumes a one-shot fault.
 * Caller holds g_mu. */
static HDerror take_fault(device_t *d)
{
    if (d->fault_persistent) return d->fault_persistent;
    if (d->fault_once) {
        HDerror e = d->fault_once;
        d->fault_once = 0;
        return e;
    }
    return 0;
}

/* The calling thread's current device, or NULL after pushing HD_BAD_HANDLE. */
static device_t *current_locked(void)
{
    device_t *d = dev_of(t_current);
    if (!d) push_error(HD_BAD_HANDLE, 0);
    return d;
}

/* ---- physics -------------------------------------------------------------- */

/* m a = f_motor + f_hand + f_stop - c v per axis, semi-implicit Euler in
 * SUBSTEPS sub-steps of one servo period, for every device (a device not
 * initialised still moves when pushed). Caller holds g_mu. */
static void integrate_locked(double dt_s)
{
    const double k_stop = 2000.0, b_stop = 2.0;  /* mechanical stop, N/m and Ns/m */
    double h = dt_s / SUBSTEPS;
    for (int k = 0; k < MAX_DEVICES; k++) {
        device_t *d = &g_dev[k];
        if (!d->name[0]) continue;
        for (int s = 0; s < SUBSTEPS; s++) {
            for (int i = 0; i < 3; i++) {
                double f = d->applied_n[i] + d->hand_n[i] - d->damping_ns_per_m * d->v_m_s[i];
                double over = fabs(d->x_m[i]) - d->workspace_half_m;
                if (over > 0.0) f -= copysign(1.0, d->x_m[i]) * (k_stop * over) + b_stop * d->v_m_s[i];
                d->v_m_s[i] += h * f / d->mass_kg;
                d->x_m[i] += h * d->v_m_s[i];
            }
        }
    }
}

/* ---- servo thread --------------------------------------------------------- */

static int64_t ts_ns(const struct timespec *t) { return (int64_t)t->tv_sec * 1000000000LL + t->tv_nsec; }

static void ts_add(struct timespec *t, long ns)
{
    t->tv_nsec += ns;
    while (t->tv_nsec >= 1000000000L) { t->tv_nsec -= 1000000000L; t->tv_sec++; }
}

static void remove_slot_locked(int i)
{
    for (int j = i; j < g_nslots - 1; j++) g_slots[j] = g_slots[j + 1];
    g_nslots--;
}

static void dispatch_tick(void)
{
    pthread_mutex_lock(&g_sched_mu);
    for (int i = 0; i < g_nslots;) {
        slot_t *s = &g_slots[i];
        HDSchedulerHandle h = s->handle;
        struct timespec a, b;
        clock_gettime(CLOCK_MONOTONIC, &a);
        HDCallbackCode rc = s->cb(s->data);
        clock_gettime(CLOCK_MONOTONIC, &b);
        if (!s->sync) {
            g_durations_ns[g_ncalls % DURATION_RING] = (uint32_t)(ts_ns(&b) - ts_ns(&a));
            g_ncalls++;
        }
        /* the callback may have unscheduled itself: find it again */
        if (i >= g_nslots || g_slots[i].handle != h) continue;
        if (rc == HD_CALLBACK_DONE) {
            if (s->sync) {
                pthread_mutex_lock(&g_sync_mu);
                s->done = 1;
                pthread_cond_broadcast(&g_sync_cv);
                pthread_mutex_unlock(&g_sync_mu);
            }
            remove_slot_locked(i);
            continue;
        }
        i++;
    }
    pthread_mutex_unlock(&g_sched_mu);
}

static void *servo_main(void *arg)
{
    (void)arg;
    t_is_servo = 1;
    struct timespec next, now, last;
    clock_gettime(CLOCK_MONOTONIC, &next);
    last = next;
    while (!g_stop) {
        long period_ns = (long)(1000000000UL / g_rate_hz);
        ts_add(&next, period_ns);
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL) == EINTR) {}
        clock_gettime(CLOCK_MONOTONIC, &now);
        int64_t late = ts_ns(&now) - ts_ns(&next);
        if (late >= period_ns) {  /* deadlines passed while we were busy: count and skip them */
            long skipped = (long)(late / period_ns);
            g_missed += (unsigned long long)skipped;
            ts_add(&next, skipped * period_ns);
        }
        int64_t dt = ts_ns(&now) - ts_ns(&last);
        last = now;
        if (dt > 0) g_instant_rate_hz = 1e9 / (double)dt;
        if (!g_stalled) {
            g_tick++;
            dispatch_tick();
        }
        pthread_mutex_lock(&g_mu);
        integrate_locked(period_ns * 1e-9);
        pthread_mutex_unlock(&g_mu);
    }
    return NULL;
}

/* ---- device ---------------------------------------------------------------- */

EXPORT HHD hdInitDevice(HDstring pConfigName)
{
    __sync_fetch_and_add(&n_init, 1);
    pthread_mutex_lock(&g_mu);
    HHD out = HD_INVALID_HANDLE;
    int k = find_device_locked(pConfigName);
    if (k < 0) {
        push_error(HD_COMM_CONFIG_ERROR, 0);  /* no such configuration */
    } else if (g_dev[k].initialized) {
        push_error(HD_DEVICE_ALREADY_INITIATED, 0);
    } else if (g_dev[k].fault_persistent) {
        push_error(g_dev[k].fault_persistent, 0);
    } else {
        device_t *d = &g_dev[k];
        d->initialized = 1;
        d->force_output = 1;  /* libHD enables force output at initialisation */
        zero3(d->applied_n);
        out = t_current = (HHD)(k + 1);
    }
    pthread_mutex_unlock(&g_mu);
    return out;
}

EXPORT void hdDisableDevice(HHD hHD)
{
    __sync_fetch_and_add(&n_disable_device, 1);
    pthread_mutex_lock(&g_mu);
    device_t *d = dev_of(hHD);
    if (!d) {
        push_error(HD_BAD_HANDLE, 0);
    } else {
        d->initialized = 0;
        zero3(d->applied_n);
        if (t_current == hHD) t_current = HD_INVALID_HANDLE;
    }
    pthread_mutex_unlock(&g_mu);
}

EXPORT void hdMakeCurrentDevice(HHD hHD)
{
    pthread_mutex_lock(&g_mu);
    if (!dev_of(hHD)) push_error(HD_BAD_HANDLE, 0);
    else t_current = hHD;
    pthread_mutex_unlock(&g_mu);
}

EXPORT HHD hdGetCurrentDevice(void) { return t_current; }

static int *cap_flag(device_t *d, HDenum cap)
{
    switch (cap) {
    case HD_FORCE_OUTPUT: return &d->force_output;
    case HD_MAX_FORCE_CLAMPING: return &d->max_force_clamping;
    case HD_FORCE_RAMPING: return &d->force_ramping;
    case HD_SOFTWARE_FORCE_LIMIT: return &d->software_force_limit;
    default: return NULL;
    }
}

static void set_cap(HDenum cap, int on)
{
    pthread_mutex_lock(&g_mu);
    device_t *d = current_locked();
    int *flag = d ? cap_flag(d, cap) : NULL;
    if (!d) {
    } else if (!flag) {
        push_error(HD_INVALID_ENUM, 0);
    } else {
        *flag = on;
        if (cap == HD_FORCE_OUTPUT && !on) zero3(d->applied_n);  /* motors off at once */
    }
    pthread_mutex_unlock(&g_mu);
}

EXPORT void hdEnable(HDenum cap) { __sync_fetch_and_add(&n_enable, 1); set_cap(cap, 1); }
EXPORT void hdDisable(HDenum cap) { __sync_fetch_and_add(&n_disable, 1); set_cap(cap, 0); }

EXPORT HDboolean hdIsEnabled(HDenum cap)
{
    pthread_mutex_lock(&g_mu);
    device_t *d = current_locked();
    int *flag = d ? cap_flag(d, cap) : NULL;
    HDboolean out = 0;
    if (d && !flag) push_error(HD_INVALID_ENUM, 0);
    else if (flag) out = (HDboolean)(*flag != 0);
    pthread_mutex_unlock(&g_mu);
    return out;
}

/* ---- frames ---------------------------------------------------------------- */

static __thread device_t *t_frame_dev;

EXPORT void hdBeginFrame(HHD hHD)
{
    __sync_fetch_and_add(&n_begin, 1);
    pthread_mutex_lock(&g_mu);
    device_t *d = dev_of(hHD);
    if (!d) {
        push_error(HD_BAD_HANDLE, 0);
        pthread_mutex_unlock(&g_mu);
        return;
    }
    if (t_depth == 0 && t_is_servo && d->frame_done_tick == g_tick) {
        push_error(HD_ILLEGAL_BEGIN, 0);  /* one frame per device per tick */
        pthread_mutex_unlock(&g_mu);
        return;
    }
    if (d->fault_persistent) push_error(d->fault_persistent, 0);  /* one-shot faults are taken at hdEndFrame */
    t_current = hHD;  /* a frame makes its device current */
    if (t_depth == 0) {
        t_frame_dev = d;
        for (int i = 0; i < 3; i++) {
            t_snap_pos_mm[i] = d->x_m[i] * 1000.0;
            t_snap_vel_mm_s[i] = d->v_m_s[i] * 1000.0;
            t_snap_gimbal[i] = d->gimbal_rad[i];
        }
        t_snap_buttons = d->buttons;
        t_snap_inkwell = d->inkwell;
        zero3(t_pending_n);  /* the frame's force starts at zero */
    }
    t_depth++;
    pthread_mutex_unlock(&g_mu);
}

EXPORT void hdEndFrame(HHD hHD)
{
    __sync_fetch_and_add(&n_end, 1);
    pthread_mutex_lock(&g_mu);
    if (t_depth == 0) {
        push_error(HD_ILLEGAL_END, 0);
        pthread_mutex_unlock(&g_mu);
        return;
    }
    if (--t_depth > 0) {
        pthread_mutex_unlock(&g_mu);
        return;
    }
    device_t *d = dev_of(hHD);
    if (!d || d != t_frame_dev) {
        push_error(HD_BAD_HANDLE, 0);
        t_frame_dev = NULL;
        pthread_mutex_unlock(&g_mu);
        return;
    }
    t_frame_dev = NULL;
    if (t_is_servo) d->frame_done_tick = g_tick;
    HDerror e = take_fault(d);
    double norm = sqrt(t_pending_n[0] * t_pending_n[0] + t_pending_n[1] * t_pending_n[1] + t_pending_n[2] * t_pending_n[2]);
    if (e) {
        push_error(e, 0);
        zero3(d->applied_n);
    } else if (!isfinite(norm)) {
        push_error(HD_FORCE_ERROR, 0);
        zero3(d->applied_n);
    } else if (norm > d->nominal_max_force_n && !d->max_force_clamping) {
        push_error(HD_EXCEEDED_MAX_FORCE, (int)(norm * 1000.0));
        zero3(d->applied_n);
    } else if (!d->force_output) {
        zero3(d->applied_n);
    } else {
        double scale = (norm > d->nominal_max_force_n) ? d->nominal_max_force_n / norm : 1.0;
        for (int i = 0; i < 3; i++) d->applied_n[i] = t_pending_n[i] * scale;
    }
    pthread_mutex_unlock(&g_mu);
}

/* ---- parameters ------------------------------------------------------------ */

/* Copies the value of pname (of the current device) into out. Returns the
 * number of values, 0 on error (pushed). Caller holds g_mu. */
static int get_values_locked(HDenum pname, double *out)
{
    int in_frame = t_depth > 0;
    switch (pname) {
    case HD_UPDATE_RATE: out[0] = (double)g_rate_hz; return 1;
    case HD_INSTANTANEOUS_UPDATE_RATE: out[0] = g_instant_rate_hz; return 1;
    default: break;
    }
    device_t *d = current_locked();
    if (!d) return 0;
    switch (pname) {
    case HD_CURRENT_POSITION:
    case HD_CURRENT_VELOCITY:
    case HD_CURRENT_GIMBAL_ANGLES:
    case HD_CURRENT_BUTTONS:
    case HD_CURRENT_INKWELL_SWITCH:
    case HD_CURRENT_SAFETY_SWITCH: {
        if (d->fault_persistent) { push_error(d->fault_persistent, 0); return 0; }
        for (int i = 0; i < 3; i++) {
            double p = in_frame ? t_snap_pos_mm[i] : d->x_m[i] * 1000.0;
            double v = in_frame ? t_snap_vel_mm_s[i] : d->v_m_s[i] * 1000.0;
            double g = in_frame ? t_snap_gimbal[i] : d->gimbal_rad[i];
            if (pname == HD_CURRENT_POSITION) out[i] = p;
            if (pname == HD_CURRENT_VELOCITY) out[i] = v;
            if (pname == HD_CURRENT_GIMBAL_ANGLES) out[i] = g;
        }
        if (pname == HD_CURRENT_BUTTONS) { out[0] = in_frame ? t_snap_buttons : d->buttons; return 1; }
        if (pname == HD_CURRENT_INKWELL_SWITCH) { out[0] = in_frame ? t_snap_inkwell : d->inkwell; return 1; }
        if (pname == HD_CURRENT_SAFETY_SWITCH) { out[0] = 1; return 1; }
        return 3;
    }
    case HD_CURRENT_FORCE:
        for (int i = 0; i < 3; i++) out[i] = in_frame ? t_pending_n[i] : d->applied_n[i];
        return 3;
    case HD_NOMINAL_MAX_FORCE: out[0] = d->nominal_max_force_n; return 1;
    case HD_NOMINAL_MAX_CONTINUOUS_FORCE: out[0] = d->continuous_force_n; return 1;
    case HD_NOMINAL_MAX_STIFFNESS: out[0] = d->nominal_max_stiffness_n_per_mm; return 1;
    case HD_NOMINAL_MAX_DAMPING: out[0] = d->nominal_max_damping_ns_per_mm; return 1;
    case HD_INPUT_DOF: out[0] = 6; return 1;
    case HD_OUTPUT_DOF: out[0] = 3; return 1;
    default:
        push_error(HD_INVALID_ENUM, (int)pname);
        return 0;
    }
}

EXPORT void hdGetDoublev(HDenum pname, HDdouble *params)
{
    double buf[16];
    pthread_mutex_lock(&g_mu);
    int n = get_values_locked(pname, buf);
    for (int i = 0; i < n; i++) params[i] = buf[i];
    pthread_mutex_unlock(&g_mu);
}

EXPORT void hdGetIntegerv(HDenum pname, HDint *params)
{
    double buf[16];
    pthread_mutex_lock(&g_mu);
    int n = get_values_locked(pname, buf);
    for (int i = 0; i < n; i++) params[i] = (HDint)lround(buf[i]);
    pthread_mutex_unlock(&g_mu);
}

EXPORT void hdGetBooleanv(HDenum pname, HDboolean *params)
{
    double buf[16];
    pthread_mutex_lock(&g_mu);
    int n = get_values_locked(pname, buf);
    for (int i = 0; i < n; i++) params[i] = (HDboolean)(buf[i] != 0.0);
    pthread_mutex_unlock(&g_mu);
}

EXPORT HDstring hdGetString(HDenum pname)
{
    HDstring out = NULL;
    pthread_mutex_lock(&g_mu);
    device_t *d = current_locked();
    if (!d) {
    } else if (pname == HD_DEVICE_MODEL_TYPE) {
        out = d->model;
    } else if (pname == HD_DEVICE_SERIAL_NUMBER) {
        out = d->serial;
    } else {
        push_error(HD_INVALID_ENUM, (int)pname);
    }
    pthread_mutex_unlock(&g_mu);
    return out;
}

EXPORT void hdSetDoublev(HDenum pname, const HDdouble *params)
{
    pthread_mutex_lock(&g_mu);
    if (pname != HD_CURRENT_FORCE) {
        push_error(HD_INVALID_ENUM, (int)pname);
    } else if (!current_locked()) {
    } else if (t_depth == 0) {
        push_error(HD_FRAME_ERROR, 0);  /* forces are set inside a frame */
    } else {
        for (int i = 0; i < 3; i++) t_pending_n[i] = params[i];
    }
    pthread_mutex_unlock(&g_mu);
}

/* ---- errors ---------------------------------------------------------------- */

EXPORT HDErrorInfo hdGetError(void)
{
    HDErrorInfo e;
    if (t_nerrors == 0) {
        e.errorCode = HD_SUCCESS;
        e.internalErrorCode = 0;
        e.hHD = t_current;
        return e;
    }
    e = t_errors[0];  /* oldest first */
    for (int i = 1; i < t_nerrors; i++) t_errors[i - 1] = t_errors[i];
    t_nerrors--;
    return e;
}

EXPORT HDstring hdGetErrorString(HDerror code)
{
    switch (code) {
    case HD_SUCCESS: return "No error";
    case HD_INVALID_ENUM: return "Invalid enumeration value";
    case HD_INVALID_VALUE: return "Invalid value";
    case HD_INVALID_OPERATION: return "Invalid operation";
    case HD_BAD_HANDLE: return "Invalid device handle";
    case HD_WARM_MOTORS: return "Motors are warm; forces reduced";
    case HD_EXCEEDED_MAX_FORCE: return "Commanded force exceeded the nominal maximum force";
    case HD_EXCEEDED_MAX_FORCE_IMPULSE: return "Commanded force changed faster than the impulse limit";
    case HD_EXCEEDED_MAX_VELOCITY: return "Device velocity exceeded the safety limit";
    case HD_FORCE_ERROR: return "Error while commanding a force";
    case HD_DEVICE_FAULT: return "The device reported a fault";
    case HD_DEVICE_ALREADY_INITIATED: return "The device is already initialized";
    case HD_COMM_ERROR: return "Communication with the device failed";
    case HD_COMM_CONFIG_ERROR: return "The device configuration could not be found";
    case HD_TIMER_ERROR: return "The servo timer failed";
    case HD_ILLEGAL_BEGIN: return "Illegal begin frame";
    case HD_ILLEGAL_END: return "Illegal end frame";
    case HD_FRAME_ERROR: return "Call not allowed outside a frame";
    case HD_INVALID_PRIORITY: return "Invalid scheduler priority";
    case HD_SCHEDULER_FULL: return "The scheduler has no room for another callback";
    case HD_INVALID_LICENSE: return "No valid license";
    default: return "Unknown error";
    }
}

/* ---- scheduler --------------------------------------------------------------- */

EXPORT void hdSetSchedulerRate(HDulong nRate)
{
    if (nRate < 100 || nRate > 2000) push_error(HD_INVALID_VALUE, (int)nRate);
    else g_rate_hz = nRate;
}

EXPORT void hdStartScheduler(void)
{
    __sync_fetch_and_add(&n_start, 1);
    if (g_running) return;
    g_stop = 0;
    if (pthread_create(&g_thread, NULL, servo_main, NULL) != 0) {
        push_error(HD_TIMER_ERROR, errno);
        return;
    }
    g_running = 1;
}

EXPORT void hdStopScheduler(void)
{
    __sync_fetch_and_add(&n_stop, 1);
    if (!g_running) return;
    if (t_is_servo) {
        push_error(HD_INVALID_OPERATION, 0);  /* the servo thread cannot join itself */
        return;
    }
    g_stop = 1;
    pthread_join(g_thread, NULL);
    g_running = 0;
    pthread_mutex_lock(&g_sync_mu);  /* wake synchronous callers: nothing will run them now */
    pthread_cond_broadcast(&g_sync_cv);
    pthread_mutex_unlock(&g_sync_mu);
}

static HDSchedulerHandle add_slot(HDSchedulerCallback cb, void *data, HDushort prio, int sync)
{
    pthread_mutex_lock(&g_sched_mu);
    if (g_nslots >= MAX_CALLBACKS) {
        pthread_mutex_unlock(&g_sched_mu);
        push_error(HD_SCHEDULER_FULL, 0);
        return 0;
    }
    int pos = g_nslots;  /* keep the table sorted by priority, highest first */
    while (pos > 0 && g_slots[pos - 1].priority < prio) {
        g_slots[pos] = g_slots[pos - 1];
        pos--;
    }
    slot_t s = {cb, data, prio, g_next_handle++, sync, 0};
    g_slots[pos] = s;
    g_nslots++;
    pthread_mutex_unlock(&g_sched_mu);
    return s.handle;
}

EXPORT HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback pCallback, void *pUserData, HDushort nPriority)
{
    __sync_fetch_and_add(&n_schedule_async, 1);
    if (!pCallback) { push_error(HD_INVALID_VALUE, 0); return 0; }
    return add_slot(pCallback, pUserData, nPriority, 0);
}

EXPORT void hdScheduleSynchronous(HDSchedulerCallback pCallback, void *pUserData, HDushort nPriority)
{
    __sync_fetch_and_add(&n_schedule_sync, 1);
    if (!pCallback) { push_error(HD_INVALID_VALUE, 0); return; }
    if (!g_running || t_is_servo) {
        /* no servo thread to run it on: run it here until it is done */
        for (int i = 0; i < 1000000 && pCallback(pUserData) != HD_CALLBACK_DONE; i++) {}
        return;
    }
    HDSchedulerHandle h = add_slot(pCallback, pUserData, nPriority, 1);
    if (!h) return;
    pthread_mutex_lock(&g_sync_mu);
    for (;;) {
        int found = 0, done = 0;
        pthread_mutex_lock(&g_sched_mu);
        for (int i = 0; i < g_nslots; i++)
            if (g_slots[i].handle == h) { found = 1; done = g_slots[i].done; }
        pthread_mutex_unlock(&g_sched_mu);
        if (!found || done || !g_running) break;
        struct timespec t;
        clock_gettime(CLOCK_REALTIME, &t);
        ts_add(&t, 10000000L);
        pthread_cond_timedwait(&g_sync_cv, &g_sync_mu, &t);
    }
    pthread_mutex_unlock(&g_sync_mu);
    pthread_mutex_lock(&g_sched_mu);  /* never leave a stale synchronous slot behind */
    for (int i = 0; i < g_nslots; i++)
        if (g_slots[i].handle == h) { remove_slot_locked(i); break; }
    pthread_mutex_unlock(&g_sched_mu);
}

EXPORT void hdUnschedule(HDSchedulerHandle hHandle)
{
    __sync_fetch_and_add(&n_unschedule, 1);
    /* Taking the table lock waits for a tick in progress: once this returns,
     * the callback will not be called again. */
    pthread_mutex_lock(&g_sched_mu);
    int found = 0;
    for (int i = 0; i < g_nslots; i++)
        if (g_slots[i].handle == hHandle) { remove_slot_locked(i); found = 1; break; }
    pthread_mutex_unlock(&g_sched_mu);
    if (!found) push_error(HD_INVALID_OPERATION, (int)hHandle);
}

/* ---- calibration ------------------------------------------------------------- */

EXPORT HDenum hdCheckCalibration(void)
{
    pthread_mutex_lock(&g_mu);
    device_t *d = current_locked();
    HDenum out = (d && d->calibration_needed) ? HD_CALIBRATION_NEEDS_UPDATE : HD_CALIBRATION_OK;
    pthread_mutex_unlock(&g_mu);
    return out;
}

EXPORT void hdUpdateCalibration(HDenum style)
{
    pthread_mutex_lock(&g_mu);
    device_t *d = current_locked();
    if (!d) {
    } else if (style != HD_CALIBRATION_ENCODER_RESET && style != HD_CALIBRATION_AUTO && style != HD_CALIBRATION_INKWELL) {
        push_error(HD_INVALID_VALUE, (int)style);
    } else {
        d->calibration_needed = 0;
    }
    pthread_mutex_unlock(&g_mu);
}

/* ---- stub controls (not part of libHD) --------------------------------------- */
/* They act on the device chosen with stub_select (0, the default device, first). */

EXPORT void stub_reset(void)
{
    hdStopScheduler();
    pthread_mutex_lock(&g_sched_mu);
    g_nslots = 0;
    pthread_mutex_unlock(&g_sched_mu);
    pthread_mutex_lock(&g_mu);
    set_defaults();
    pthread_mutex_unlock(&g_mu);
    g_stalled = 0;
    g_rate_hz = 1000;
    g_tick = 0;
    g_missed = 0;
    g_ncalls = 0;
    n_init = n_disable_device = n_start = n_stop = n_schedule_async = n_schedule_sync = 0;
    n_unschedule = n_begin = n_end = n_enable = n_disable = 0;
    t_nerrors = 0;
    t_depth = 0;
    t_current = HD_INVALID_HANDLE;
}

/* Adds a device configuration named name and selects it; returns its index or -1. */
EXPORT int stub_add_device(const char *name)
{
    pthread_mutex_lock(&g_mu);
    int k = (name && *name) ? add_device_locked(name) : -1;
    if (k >= 0) g_sel = k;
    pthread_mutex_unlock(&g_mu);
    return k;
}

EXPORT int stub_select(int index)
{
    if (index < 0 || index >= MAX_DEVICES || !g_dev[index].name[0]) return -1;
    g_sel = index;
    return index;
}

#define SEL (&g_dev[g_sel])

EXPORT void stub_set_model(const char *model)
{
    pthread_mutex_lock(&g_mu);
    snprintf(SEL->model, sizeof SEL->model, "%s", model ? model : "");
    pthread_mutex_unlock(&g_mu);
}

EXPORT void stub_set_nominal_max_force(double force_n)
{
    pthread_mutex_lock(&g_mu);
    SEL->nominal_max_force_n = force_n;
    pthread_mutex_unlock(&g_mu);
}

EXPORT void stub_set_plant(double mass_kg, double damping_ns_per_m)
{
    pthread_mutex_lock(&g_mu);
    if (mass_kg > 0.0) SEL->mass_kg = mass_kg;
    if (damping_ns_per_m >= 0.0) SEL->damping_ns_per_m = damping_ns_per_m;
    pthread_mutex_unlock(&g_mu);
}

EXPORT void stub_set_hand_force(double fx_n, double fy_n, double fz_n)
{
    pthread_mutex_lock(&g_mu);
    SEL->hand_n[0] = fx_n; SEL->hand_n[1] = fy_n; SEL->hand_n[2] = fz_n;
    pthread_mutex_unlock(&g_mu);
}

EXPORT void stub_set_state_mm(double x, double y, double z, double vx, double vy, double vz)
{
    pthread_mutex_lock(&g_mu);
    SEL->x_m[0] = x * 1e-3; SEL->x_m[1] = y * 1e-3; SEL->x_m[2] = z * 1e-3;
    SEL->v_m_s[0] = vx * 1e-3; SEL->v_m_s[1] = vy * 1e-3; SEL->v_m_s[2] = vz * 1e-3;
    pthread_mutex_unlock(&g_mu);
}

EXPORT void stub_get_state_mm(double *pos_mm, double *vel_mm_s)
{
    pthread_mutex_lock(&g_mu);
    for (int i = 0; i < 3; i++) { pos_mm[i] = SEL->x_m[i] * 1e3; vel_mm_s[i] = SEL->v_m_s[i] * 1e3; }
    pthread_mutex_unlock(&g_mu);
}

EXPORT void stub_get_applied_force(double *force_n)
{
    pthread_mutex_lock(&g_mu);
    for (int i = 0; i < 3; i++) force_n[i] = SEL->applied_n[i];
    pthread_mutex_unlock(&g_mu);
}

EXPORT int stub_force_output_enabled(void) { return SEL->force_output; }

EXPORT void stub_set_gimbal(double a, double b, double c)
{
    pthread_mutex_lock(&g_mu);
    SEL->gimbal_rad[0] = a; SEL->gimbal_rad[1] = b; SEL->gimbal_rad[2] = c;
    pthread_mutex_unlock(&g_mu);
}

EXPORT void stub_set_buttons(int buttons)
{
    pthread_mutex_lock(&g_mu);
    SEL->buttons = buttons;
    pthread_mutex_unlock(&g_mu);
}

EXPORT void stub_set_calibration_needed(int needed) { SEL->calibration_needed = needed; }

EXPORT void stub_inject_error(HDerror code)
{
    pthread_mutex_lock(&g_mu);
    if (code == HD_COMM_ERROR || code == HD_DEVICE_FAULT) {
        SEL->fault_persistent = code;
        zero3(SEL->applied_n);  /* amplifiers off / link down: no force reaches the hand */
    } else {
        SEL->fault_once = code;
    }
    pthread_mutex_unlock(&g_mu);
}

EXPORT void stub_clear_errors(void)
{
    pthread_mutex_lock(&g_mu);
    SEL->fault_persistent = 0;
    SEL->fault_once = 0;
    pthread_mutex_unlock(&g_mu);
}

EXPORT void stub_stall_scheduler(int stalled) { g_stalled = stalled; }
EXPORT unsigned long long stub_get_tick_count(void) { return g_tick; }
EXPORT unsigned long long stub_missed_ticks(void) { return g_missed; }
EXPORT int stub_scheduler_running(void) { return g_running; }

EXPORT int stub_scheduled_count(void)
{
    pthread_mutex_lock(&g_sched_mu);
    int n = g_nslots;
    pthread_mutex_unlock(&g_sched_mu);
    return n;
}

EXPORT long stub_call_count(const char *name)
{
    static const struct { const char *name; volatile long *count; } table[] = {
        {"hdInitDevice", &n_init}, {"hdDisableDevice", &n_disable_device},
        {"hdStartScheduler", &n_start}, {"hdStopScheduler", &n_stop},
        {"hdScheduleAsynchronous", &n_schedule_async}, {"hdScheduleSynchronous", &n_schedule_sync},
        {"hdUnschedule", &n_unschedule}, {"hdBeginFrame", &n_begin}, {"hdEndFrame", &n_end},
        {"hdEnable", &n_enable}, {"hdDisable", &n_disable},
    };
    for (size_t i = 0; i < sizeof table / sizeof table[0]; i++)
        if (name && strcmp(name, table[i].name) == 0) return *table[i].count;
    return -1;
}

/* Durations (ns) of the most recent asynchronous callback calls, oldest first.
 * Returns how many were copied (at most n and at most the ring size). */
EXPORT int stub_callback_durations(uint32_t *out, int n)
{
    unsigned long long total = g_ncalls;
    unsigned long long avail = total < DURATION_RING ? total : DURATION_RING;
    if ((unsigned long long)n > avail) n = (int)avail;
    for (int i = 0; i < n; i++) out[i] = g_durations_ns[(total - (unsigned long long)n + (unsigned long long)i) % DURATION_RING];
    return n;
}

EXPORT unsigned long long stub_callback_calls(void) { return g_ncalls; }

/* At process exit, write the cleanup counters to $LIBHD_STUB_REPORT (tests use
 * it to check what a process did before it died). The servo thread is told to
 * stop but not joined: after the interpreter is gone it may never return. */
static int n_initialized(void)
{
    int n = 0;
    for (int i = 0; i < MAX_DEVICES; i++) n += g_dev[i].initialized;
    return n;
}

__attribute__((destructor)) static void stub_unload(void)
{
    const char *path = getenv("LIBHD_STUB_REPORT");
    if (path && *path) {
        FILE *f = fopen(path, "w");
        if (f) {
            fprintf(f, "hdInitDevice=%ld\nhdUnschedule=%ld\nhdStopScheduler=%ld\nhdDisableDevice=%ld\n"
                       "scheduler_running=%d\ninitialized=%d\nscheduled=%d\n",
                    n_init, n_unschedule, n_stop, n_disable_device, g_running, n_initialized(), g_nslots);
            fclose(f);
        }
    }
    g_stop = 1;
}
