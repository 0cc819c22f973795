/* hil.canbus._shm_native: the shared-memory ring of a ``shm:`` CAN channel (see hil/canbus/shm.py).
 *
 * One file per channel (``<channel>.shm`` in the 0700 directory), mmap'd by every node:
 *
 *   header (HEADER_SIZE bytes): magic, version, sizes, next node id, write_seq (frames ever
 *           published), a process-shared robust mutex (writers and membership), NSLOTS slots;
 *   ring   (RING_FRAMES * 80 bytes): frame seq s lives at s % RING_FRAMES, in the 80-byte FRAME
 *           layout of the socket bus (hil/canbus/broker.py: "<dHBBI64s").
 *
 * A slot is one node: state, node id, pid, flags (reader, echo own), name, ``armed`` (the node
 * sleeps, or returned empty-handed: poke its FIFO) and ``read_seq`` (next seq it reads).
 * Each node owns a FIFO ``<channel>.shm.<slot>``, opened O_RDWR and flock'ed for its life:
 * the flock says "alive" (the kernel drops it when the process dies, whatever the pid does
 * next), the FIFO is the node's wake-up and its selectable fileno().
 *
 * send: under the mutex, if the slowest live reader is less than a ring behind, copy the
 * frames in, stamp each with the bus time and the sender's node id, publish write_seq
 * (release). The mutex order is the bus's one total order. Then every armed reader is
 * disarmed (exchange) and poked with one byte. A full ring returns "full" and shm.py waits
 * (draining its own input, reaping dead readers): lossless.
 * recv: copy frames read_seq..write_seq (acquire), skip own unless echo, publish read_seq.
 * With nothing to read: empty the FIFO, arm, re-check (seq_cst: either the writer sees armed
 * or we see its frame), then ppoll the FIFO without the GIL. A FIFO byte is left in place when
 * frames are found, so fileno() stays readable while frames may be unread.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <errno.h>
#include <fcntl.h>
#include <limits.h>
#include <poll.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <sys/file.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#define MAGIC "DDMRSHM1"
#define VERSION 1
#define NSLOTS 256
#define RING_FRAMES 4096 /* a power of two */
#define FRAME_SIZE 80
#define MAX_TAKE 64 /* frames one recv returns at most */
#define HEADER_SIZE 20480
#define MAP_SIZE (HEADER_SIZE + (size_t)RING_FRAMES * FRAME_SIZE)

enum { SL_FREE = 0, SL_USED = 1 };
enum { F_READER = 1, F_ECHO = 2, F_CLAIM = 4 };

typedef struct {
    _Atomic uint32_t state;
    uint32_t node_id;
    uint32_t pid;
    uint32_t flags;
    _Atomic uint32_t armed;
    uint32_t pad;
    _Atomic uint64_t read_seq;
    char name[32];
} slot_t;

typedef struct {
    char magic[8];
    uint32_t version, nslots, ring_frames, frame_size;
    uint32_t next_node_id;
    _Atomic uint32_t high_slot; /* slots [0, high_slot) may be in use */
    _Atomic uint64_t write_seq;
    uint8_t pad[24];
    union {
        pthread_mutex_t m;
        uint8_t raw[64];
    } lock;
    slot_t slots[NSLOTS];
} header_t;

_Static_assert(sizeof(slot_t) == 64, "slot layout");
_Static_assert(sizeof(header_t) <= HEADER_SIZE, "header size");
_Static_assert(offsetof(header_t, write_seq) == 32, "header layout");

typedef struct {
    PyObject_HEAD
    header_t *h;
    uint8_t *ring;
    int slot; /* -1: not joined */
    uint32_t node_id;
    uint32_t flags;
    int fifo_fd;
    char *prefix; /* the .shm file's path: FIFOs are prefix.<slot> */
    int peer_fd[NSLOTS];
    uint32_t peer_node[NSLOTS];
    PyObject *cls, *channel, *peers, *refresh; /* recv_msgs: Frame, channel, {node id: NodeInfo}, peers' refresh */
    Py_ssize_t off[13]; /* where cls keeps each slot of FRAME_SLOTS (its member descriptors' offsets) */
} Ring;

/* the slots one_frame sets, in this order; configure() finds each one's offset in cls */
static const char *FRAME_SLOTS[13] = {"sender", "timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
                                      "is_error_frame", "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch",
                                      "error_state_indicator"};

static PyObject *ring_error; /* _shm_native.RingError */
enum { RF_EXTENDED = 0x01, RF_REMOTE = 0x02, RF_ERROR = 0x04, RF_FD = 0x08, RF_BRS = 0x10, RF_ESI = 0x20 };

static double bus_time(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

/* called with the GIL held; a busy mutex is waited for without it (its holder may be a thread of ours) */
static int lock_ring(header_t *h)
{
    int rc = pthread_mutex_trylock(&h->lock.m);
    if (rc == EBUSY) {
        Py_BEGIN_ALLOW_THREADS
        rc = pthread_mutex_lock(&h->lock.m);
        Py_END_ALLOW_THREADS
    }
    if (rc == EOWNERDEAD) { /* a writer died holding it: every update under it is publish-last */
        pthread_mutex_consistent(&h->lock.m);
        rc = 0;
    }
    return rc;
}

static void unlock_ring(header_t *h) { pthread_mutex_unlock(&h->lock.m); }

static void fifo_path(const Ring *r, int slot, char *out)
{
    snprintf(out, PATH_MAX, "%s.%d", r->prefix, slot);
}

/* the owner of a used slot holds a flock on its FIFO: a lock we can take means it is gone */
static int slot_alive(const Ring *r, int i)
{
    char p[PATH_MAX];
    fifo_path(r, i, p);
    int fd = open(p, O_RDWR | O_NONBLOCK | O_CLOEXEC);
    if (fd < 0)
        return errno == ENOENT ? 0 : 1;
    int alive = 1;
    if (flock(fd, LOCK_EX | LOCK_NB) == 0)
        alive = 0;
    close(fd);
    return alive;
}

static void free_slot(Ring *r, int i) /* under the mutex */
{
    char p[PATH_MAX];
    fifo_path(r, i, p);
    unlink(p);
    atomic_store(&r->h->slots[i].state, SL_FREE);
}

/* ------------------------------------------------------------------ init */

static PyObject *py_init(PyObject *mod, PyObject *args)
{
    (void)mod;
    int fd;
    if (!PyArg_ParseTuple(args, "i", &fd))
        return NULL;
    if (ftruncate(fd, (off_t)MAP_SIZE) < 0)
        return PyErr_SetFromErrno(PyExc_OSError);
    void *m = mmap(NULL, MAP_SIZE, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    if (m == MAP_FAILED)
        return PyErr_SetFromErrno(PyExc_OSError);
    header_t *h = m;
    memset(h, 0, HEADER_SIZE);
    h->version = VERSION;
    h->nslots = NSLOTS;
    h->ring_frames = RING_FRAMES;
    h->frame_size = FRAME_SIZE;
    h->next_node_id = 1;
    pthread_mutexattr_t a;
    pthread_mutexattr_init(&a);
    pthread_mutexattr_setpshared(&a, PTHREAD_PROCESS_SHARED);
    pthread_mutexattr_setrobust(&a, PTHREAD_MUTEX_ROBUST);
    int rc = pthread_mutex_init(&h->lock.m, &a);
    pthread_mutexattr_destroy(&a);
    if (rc) {
        munmap(m, MAP_SIZE);
        errno = rc;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    memcpy(h->magic, MAGIC, 8); /* last: a file with the magic is complete */
    munmap(m, MAP_SIZE);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------ Ring */

static int Ring_init(Ring *self, PyObject *args, PyObject *kw)
{
    (void)kw;
    const char *path;
    int fd;
    if (!PyArg_ParseTuple(args, "si", &path, &fd))
        return -1;
    self->slot = -1;
    self->fifo_fd = -1;
    for (int i = 0; i < NSLOTS; i++)
        self->peer_fd[i] = -1;
    struct stat st;
    if (fstat(fd, &st) < 0) {
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    if ((size_t)st.st_size != MAP_SIZE) {
        PyErr_Format(ring_error, "is %lld bytes, not the %zu bytes of a shm CAN channel v%d", (long long)st.st_size,
                     (size_t)MAP_SIZE, VERSION);
        return -1;
    }
    void *m = mmap(NULL, MAP_SIZE, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    if (m == MAP_FAILED) {
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    header_t *h = m;
    if (memcmp(h->magic, MAGIC, 8) || h->version != VERSION || h->nslots != NSLOTS || h->ring_frames != RING_FRAMES ||
        h->frame_size != FRAME_SIZE) {
        munmap(m, MAP_SIZE);
        PyErr_Format(ring_error, "is not a shm CAN channel v%d (magic, version or sizes differ)", VERSION);
        return -1;
    }
    self->prefix = strdup(path);
    if (!self->prefix) {
        munmap(m, MAP_SIZE);
        PyErr_NoMemory();
        return -1;
    }
    self->h = h;
    self->ring = (uint8_t *)m + HEADER_SIZE;
    return 0;
}

static void close_peers(Ring *self)
{
    for (int i = 0; i < NSLOTS; i++)
        if (self->peer_fd[i] >= 0) {
            close(self->peer_fd[i]);
            self->peer_fd[i] = -1;
        }
}

static void do_leave(Ring *self)
{
    if (self->slot < 0 || !self->h)
        return;
    if (lock_ring(self->h) == 0) {
        slot_t *s = &self->h->slots[self->slot];
        if (atomic_load(&s->state) == SL_USED && s->node_id == self->node_id)
            free_slot(self, self->slot);
        unlock_ring(self->h);
    }
    self->slot = -1;
    if (write(self->fifo_fd, "!", 1) < 0) { /* wakes a thread of ours asleep in recv: it sees slot -1 */
    }
    close(self->fifo_fd);
    self->fifo_fd = -1;
    close_peers(self);
}

static void Ring_dealloc(Ring *self)
{
    do_leave(self);
    if (self->h)
        munmap(self->h, MAP_SIZE);
    free(self->prefix);
    Py_CLEAR(self->cls);
    Py_CLEAR(self->channel);
    Py_CLEAR(self->peers);
    Py_CLEAR(self->refresh);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* join(flags, name) -> (slot, node_id, fifo_fd) | ("busy", holder pid) */
static PyObject *Ring_join(Ring *self, PyObject *args)
{
    unsigned flags;
    Py_buffer name;
    if (!PyArg_ParseTuple(args, "Iy*", &flags, &name))
        return NULL;
    if (self->slot >= 0) {
        PyBuffer_Release(&name);
        PyErr_SetString(ring_error, "already joined");
        return NULL;
    }
    char nm[32] = {0};
    memcpy(nm, name.buf, name.len < 32 ? (size_t)name.len : 32);
    PyBuffer_Release(&name);
    header_t *h = self->h;
    if (lock_ring(h)) {
        PyErr_SetString(ring_error, "cannot lock the channel's mutex");
        return NULL;
    }
    int chosen = -1;
    uint32_t high = atomic_load(&h->high_slot);
    for (uint32_t i = 0; i < high; i++) {
        slot_t *s = &h->slots[i];
        if (atomic_load(&s->state) != SL_USED)
            goto free_candidate;
        if (!slot_alive(self, (int)i)) {
            free_slot(self, (int)i);
            goto free_candidate;
        }
        if ((flags & F_CLAIM) && (s->flags & F_CLAIM) && !memcmp(s->name, nm, 32)) {
            uint32_t pid = s->pid;
            unlock_ring(h);
            return Py_BuildValue("(sI)", "busy", pid);
        }
        continue;
    free_candidate:
        if (chosen < 0)
            chosen = (int)i;
    }
    if (chosen < 0) {
        if (high >= NSLOTS) {
            unlock_ring(h);
            PyErr_Format(ring_error, "has %d nodes, as many as it holds", NSLOTS);
            return NULL;
        }
        chosen = (int)high;
    }
    char p[PATH_MAX];
    fifo_path(self, chosen, p);
    unlink(p);
    int fd = -1;
    if (mkfifo(p, 0600) < 0 || (fd = open(p, O_RDWR | O_NONBLOCK | O_CLOEXEC)) < 0 || flock(fd, LOCK_EX | LOCK_NB) < 0) {
        int e = errno;
        if (fd >= 0)
            close(fd);
        unlink(p);
        unlock_ring(h);
        errno = e;
        return PyErr_SetFromErrnoWithFilename(PyExc_OSError, p);
    }
    /* a node id no used slot has (origin is 16 bits on the wire; 0 is nobody) */
    uint32_t id = h->next_node_id;
    for (;;) {
        if (id == 0 || id > 0xFFFF)
            id = 1;
        int taken = 0;
        for (uint32_t i = 0; i < high; i++)
            if ((int)i != chosen && atomic_load(&h->slots[i].state) == SL_USED && h->slots[i].node_id == id)
                taken = 1;
        if (!taken)
            break;
        id++;
    }
    h->next_node_id = id + 1;
    slot_t *s = &h->slots[chosen];
    s->node_id = id;
    s->pid = (uint32_t)getpid();
    s->flags = flags;
    memcpy(s->name, nm, 32);
    atomic_store(&s->armed, 0);
    atomic_store(&s->read_seq, atomic_load(&h->write_seq));
    atomic_store(&s->state, SL_USED); /* last: a half-filled slot is a free one */
    if ((uint32_t)chosen >= high)
        atomic_store(&h->high_slot, (uint32_t)chosen + 1);
    unlock_ring(h);
    self->slot = chosen;
    self->node_id = id;
    self->flags = flags;
    self->fifo_fd = fd;
    return Py_BuildValue("(iIi)", chosen, id, fd);
}

static PyObject *Ring_leave(Ring *self, PyObject *unused)
{
    (void)unused;
    do_leave(self);
    Py_RETURN_NONE;
}

static void poke(Ring *self, int i)
{
    slot_t *s = &self->h->slots[i];
    uint32_t node = s->node_id;
    if (self->peer_fd[i] < 0 || self->peer_node[i] != node) {
        if (self->peer_fd[i] >= 0)
            close(self->peer_fd[i]);
        char p[PATH_MAX];
        fifo_path(self, i, p);
        self->peer_fd[i] = open(p, O_WRONLY | O_NONBLOCK | O_CLOEXEC);
        self->peer_node[i] = node;
        if (self->peer_fd[i] < 0)
            return;
    }
    if (write(self->peer_fd[i], "!", 1) < 0 && errno != EAGAIN) { /* gone: reopen next time */
        close(self->peer_fd[i]);
        self->peer_fd[i] = -1;
    }
}

/* send(record) -> 0: published; 1: the ring is full (the slowest live reader is a ring behind) */
static PyObject *Ring_send(Ring *self, PyObject *arg)
{
    Py_buffer b;
    if (self->slot < 0) {
        PyErr_SetString(ring_error, "not joined");
        return NULL;
    }
    if (PyObject_GetBuffer(arg, &b, PyBUF_SIMPLE) < 0)
        return NULL;
    if (b.len == 0 || b.len % FRAME_SIZE || b.len / FRAME_SIZE > MAX_TAKE) {
        PyBuffer_Release(&b);
        PyErr_Format(PyExc_ValueError, "send: a record is 1..%d whole %d-byte frames, got %zd bytes", MAX_TAKE,
                     FRAME_SIZE, b.len);
        return NULL;
    }
    uint64_t k = (uint64_t)(b.len / FRAME_SIZE);
    header_t *h = self->h;
    if (lock_ring(h)) {
        PyBuffer_Release(&b);
        PyErr_SetString(ring_error, "cannot lock the channel's mutex");
        return NULL;
    }
    uint64_t w = atomic_load_explicit(&h->write_seq, memory_order_relaxed);
    uint32_t high = atomic_load(&h->high_slot);
    slot_t *me = &h->slots[self->slot];
    for (uint32_t i = 0; i < high; i++) {
        slot_t *s = &h->slots[i];
        if (atomic_load_explicit(&s->state, memory_order_acquire) != SL_USED || !(s->flags & F_READER))
            continue;
        uint64_t rs = atomic_load_explicit(&s->read_seq, memory_order_acquire);
        if (s == me && rs == w && !(self->flags & F_ECHO))
            continue; /* caught up, and its own frames it skips anyway: see below */
        if (w + k - rs > RING_FRAMES) {
            unlock_ring(h);
            PyBuffer_Release(&b);
            return PyLong_FromLong(1);
        }
    }
    double now = bus_time();
    uint16_t origin = (uint16_t)self->node_id;
    for (uint64_t j = 0; j < k; j++) {
        uint8_t *f = self->ring + ((w + j) & (RING_FRAMES - 1)) * FRAME_SIZE;
        memcpy(f, (const uint8_t *)b.buf + j * FRAME_SIZE, FRAME_SIZE);
        memcpy(f, &now, 8);
        memcpy(f + 8, &origin, 2);
    }
    atomic_store_explicit(&h->write_seq, w + k, memory_order_seq_cst);
    /* a node that skips its own frames and had read everything: past them at once, so that a
       node that only sends never holds the ring */
    if ((me->flags & F_READER) && !(self->flags & F_ECHO) &&
        atomic_load_explicit(&me->read_seq, memory_order_relaxed) == w)
        atomic_store_explicit(&me->read_seq, w + k, memory_order_release);
    unlock_ring(h);
    PyBuffer_Release(&b);
    atomic_thread_fence(memory_order_seq_cst);
    for (uint32_t i = 0; i < high; i++) {
        slot_t *s = &h->slots[i];
        if ((int)i == self->slot && !(self->flags & F_ECHO))
            continue;
        if (atomic_load_explicit(&s->armed, memory_order_seq_cst) && atomic_exchange(&s->armed, 0))
            poke(self, (int)i);
    }
    return PyLong_FromLong(0);
}

/* the frames read_seq..write_seq into out (own skipped unless echo); returns how many */
static int take(Ring *self, uint8_t *out, int max, int *dropped)
{
    slot_t *me = &self->h->slots[self->slot];
    uint64_t r = atomic_load_explicit(&me->read_seq, memory_order_relaxed);
    uint64_t w = atomic_load_explicit(&self->h->write_seq, memory_order_acquire);
    if (w - r > RING_FRAMES || atomic_load(&me->state) != SL_USED || me->node_id != self->node_id) {
        *dropped = 1;
        return 0;
    }
    int n = 0;
    uint16_t own = (uint16_t)self->node_id;
    int echo = (self->flags & F_ECHO) != 0;
    while (r < w && n < max) {
        const uint8_t *f = self->ring + (r & (RING_FRAMES - 1)) * FRAME_SIZE;
        uint16_t origin;
        memcpy(&origin, f + 8, 2);
        if (echo || origin != own) {
            memcpy(out + (size_t)n * FRAME_SIZE, f, FRAME_SIZE);
            n++;
        }
        r++;
    }
    atomic_store_explicit(&me->read_seq, r, memory_order_release);
    return n;
}

static void drain_fifo(int fd)
{
    char junk[256];
    while (read(fd, junk, sizeof junk) > 0) {
    }
}

/* wait up to timeout (<0: for ever) for frames; their count in buf (0: timed out), -1 with an exception set */
static int wait_frames(Ring *self, double timeout, uint8_t *buf)
{
    if (self->slot < 0) {
        PyErr_SetString(ring_error, "not joined");
        return -1;
    }
    struct timespec t0;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    double deadline = t0.tv_sec + t0.tv_nsec * 1e-9 + timeout;
    slot_t *me = &self->h->slots[self->slot];
    for (;;) {
        int dropped = 0;
        int n = take(self, buf, MAX_TAKE, &dropped);
        if (dropped) {
            PyErr_SetString(ring_error, "this node was dropped from the channel (its slot was reclaimed)");
            return -1;
        }
        if (n)
            return n;
        drain_fifo(self->fifo_fd);
        atomic_store_explicit(&me->armed, 1, memory_order_seq_cst);
        atomic_thread_fence(memory_order_seq_cst);
        if (atomic_load_explicit(&self->h->write_seq, memory_order_seq_cst) !=
            atomic_load_explicit(&me->read_seq, memory_order_relaxed))
            continue; /* armed stays set: a later frame pokes us, so fileno() stays truthful */
        struct timespec ts, *tp = NULL;
        if (timeout >= 0) {
            struct timespec now;
            clock_gettime(CLOCK_MONOTONIC, &now);
            double left = deadline - (now.tv_sec + now.tv_nsec * 1e-9);
            if (left <= 0)
                return 0;
            ts.tv_sec = (time_t)left;
            ts.tv_nsec = (long)((left - (double)ts.tv_sec) * 1e9);
            tp = &ts;
        }
        struct pollfd pfd = {self->fifo_fd, POLLIN, 0};
        int rc;
        Py_BEGIN_ALLOW_THREADS
        rc = ppoll(&pfd, 1, tp, NULL);
        Py_END_ALLOW_THREADS
        if (rc < 0 && errno == EINTR) {
            if (PyErr_CheckSignals() < 0)
                return -1;
        } else if (rc < 0) {
            PyErr_SetFromErrno(PyExc_OSError);
            return -1;
        }
        if (self->slot < 0) { /* left by another thread meanwhile */
            PyErr_SetString(ring_error, "not joined");
            return -1;
        }
    }
}

static int parse_timeout(PyObject *arg, double *timeout)
{
    *timeout = -1.0;
    if (arg == Py_None)
        return 0;
    *timeout = PyFloat_AsDouble(arg);
    if (*timeout == -1.0 && PyErr_Occurred())
        return -1;
    if (*timeout < 0)
        *timeout = 0;
    return 0;
}

/* recv(timeout) -> bytes: 1..64 frames, b"" on timeout. timeout None waits for ever, 0 polls */
static PyObject *Ring_recv(Ring *self, PyObject *arg)
{
    double timeout;
    uint8_t buf[MAX_TAKE * FRAME_SIZE];
    if (parse_timeout(arg, &timeout) < 0)
        return NULL;
    int n = wait_frames(self, timeout, buf);
    return n < 0 ? NULL : PyBytes_FromStringAndSize((const char *)buf, (Py_ssize_t)n * FRAME_SIZE);
}

/* one frame as a cls instance: the slots and values of hil/wire_native.c's can_frames (and so of
   UnixSocketBus._decode), sender = peers[origin], the peers refreshed once for an unknown origin */
static PyObject *one_frame(Ring *self, const uint8_t *f)
{
    double ts;
    memcpy(&ts, f, 8);
    uint16_t origin;
    uint32_t arb;
    memcpy(&origin, f + 8, 2);
    memcpy(&arb, f + 12, 4);
    uint8_t flags = f[10], length = f[11];
    PyTypeObject *cls = (PyTypeObject *)self->cls;
    PyObject *key = PyLong_FromLong(origin);
    if (!key)
        return NULL;
    PyObject *sender = PyDict_GetItemWithError(self->peers, key); /* borrowed */
    if (!sender && !PyErr_Occurred() && self->refresh != Py_None) {
        PyObject *r = PyObject_CallNoArgs(self->refresh);
        if (!r) {
            Py_DECREF(key);
            return NULL;
        }
        Py_DECREF(r);
        sender = PyDict_GetItemWithError(self->peers, key);
    }
    Py_DECREF(key);
    if (!sender) {
        if (PyErr_Occurred())
            return NULL;
        sender = Py_None;
    }
    int remote = flags & RF_REMOTE;
    Py_ssize_t n = length < 64 ? length : 64;
    PyObject *v[13];
    v[1] = PyFloat_FromDouble(ts);
    v[2] = PyLong_FromUnsignedLong(arb);
    v[7] = PyLong_FromLong(length);
    v[8] = PyByteArray_FromStringAndSize(remote ? "" : (const char *)f + 16, remote ? 0 : n);
    if (!v[1] || !v[2] || !v[7] || !v[8]) {
        Py_XDECREF(v[1]);
        Py_XDECREF(v[2]);
        Py_XDECREF(v[7]);
        Py_XDECREF(v[8]);
        return NULL;
    }
    PyObject *obj = cls->tp_alloc(cls, 0);
    if (!obj) {
        Py_DECREF(v[1]);
        Py_DECREF(v[2]);
        Py_DECREF(v[7]);
        Py_DECREF(v[8]);
        return NULL;
    }
    v[0] = Py_NewRef(sender);
    v[3] = Py_NewRef((flags & RF_EXTENDED) ? Py_True : Py_False);
    v[4] = Py_NewRef(remote ? Py_True : Py_False);
    v[5] = Py_NewRef((flags & RF_ERROR) ? Py_True : Py_False);
    v[6] = Py_NewRef(self->channel);
    v[9] = Py_NewRef((flags & RF_FD) ? Py_True : Py_False);
    v[10] = Py_NewRef(origin != (uint16_t)self->node_id ? Py_True : Py_False);
    v[11] = Py_NewRef((flags & RF_BRS) ? Py_True : Py_False);
    v[12] = Py_NewRef((flags & RF_ESI) ? Py_True : Py_False);
    for (int k = 0; k < 13; k++) /* a fresh object: every slot is NULL */
        *(PyObject **)((char *)obj + self->off[k]) = v[k];
    return obj;
}

/* configure(cls, channel, peers, refresh): what recv_msgs builds its frames with */
static PyObject *Ring_configure(Ring *self, PyObject *args)
{
    PyObject *cls, *channel, *peers, *refresh;
    if (!PyArg_ParseTuple(args, "O!OO!O", &PyType_Type, &cls, &channel, &PyDict_Type, &peers, &refresh))
        return NULL;
    Py_ssize_t off[13];
    for (int k = 0; k < 13; k++) {
        PyObject *d = PyObject_GetAttrString(cls, FRAME_SLOTS[k]);
        if (!d)
            return NULL;
        int ok = Py_IS_TYPE(d, &PyMemberDescr_Type) && ((PyMemberDescrObject *)d)->d_member->type == T_OBJECT_EX;
        if (ok)
            off[k] = ((PyMemberDescrObject *)d)->d_member->offset;
        Py_DECREF(d);
        if (!ok) {
            PyErr_Format(PyExc_TypeError, "configure: %s.%s is not a slot", ((PyTypeObject *)cls)->tp_name,
                         FRAME_SLOTS[k]);
            return NULL;
        }
    }
    memcpy(self->off, off, sizeof off);
    Py_INCREF(cls);
    Py_INCREF(channel);
    Py_INCREF(peers);
    Py_INCREF(refresh);
    Py_XSETREF(self->cls, cls);
    Py_XSETREF(self->channel, channel);
    Py_XSETREF(self->peers, peers);
    Py_XSETREF(self->refresh, refresh);
    Py_RETURN_NONE;
}

/* recv_msgs(timeout) -> [cls]: 1..64 frames, [] on timeout (configure() first) */
static PyObject *Ring_recv_msgs(Ring *self, PyObject *arg)
{
    double timeout;
    uint8_t buf[MAX_TAKE * FRAME_SIZE];
    if (!self->cls) {
        PyErr_SetString(PyExc_RuntimeError, "recv_msgs before configure");
        return NULL;
    }
    if (parse_timeout(arg, &timeout) < 0)
        return NULL;
    int n = wait_frames(self, timeout, buf);
    if (n < 0)
        return NULL;
    PyObject *out = PyList_New(n);
    for (int i = 0; out && i < n; i++) {
        PyObject *fr = one_frame(self, buf + (size_t)i * FRAME_SIZE);
        if (!fr)
            Py_CLEAR(out); /* the frames are taken: lost to this node, as a raised recv loses them */
        else
            PyList_SET_ITEM(out, i, fr);
    }
    return out;
}

/* reap() -> how many nodes behind the writer were found dead and dropped */
static PyObject *Ring_reap(Ring *self, PyObject *unused)
{
    (void)unused;
    header_t *h = self->h;
    if (lock_ring(h)) {
        PyErr_SetString(ring_error, "cannot lock the channel's mutex");
        return NULL;
    }
    uint64_t w = atomic_load(&h->write_seq);
    uint32_t high = atomic_load(&h->high_slot);
    long dropped = 0;
    for (uint32_t i = 0; i < high; i++) {
        slot_t *s = &h->slots[i];
        if ((int)i == self->slot || atomic_load(&s->state) != SL_USED)
            continue;
        if (atomic_load(&s->read_seq) != w && !slot_alive(self, (int)i)) {
            free_slot(self, (int)i);
            dropped++;
        }
    }
    unlock_ring(h);
    return PyLong_FromLong(dropped);
}

/* nodes() -> [(node_id, pid, name bytes, flags, read_seq)] of the used slots whose owner is alive */
static PyObject *Ring_nodes(Ring *self, PyObject *unused)
{
    (void)unused;
    header_t *h = self->h;
    if (lock_ring(h)) {
        PyErr_SetString(ring_error, "cannot lock the channel's mutex");
        return NULL;
    }
    PyObject *out = PyList_New(0);
    uint32_t high = atomic_load(&h->high_slot);
    for (uint32_t i = 0; out && i < high; i++) {
        slot_t *s = &h->slots[i];
        if (atomic_load(&s->state) != SL_USED || !slot_alive(self, (int)i))
            continue;
        PyObject *t = Py_BuildValue("(IIy#IK)", s->node_id, s->pid, s->name, (Py_ssize_t)strnlen(s->name, 32), s->flags,
                                     (unsigned long long)atomic_load(&s->read_seq));
        if (!t || PyList_Append(out, t) < 0)
            Py_CLEAR(out);
        Py_XDECREF(t);
    }
    unlock_ring(h);
    return out;
}

/* _hold_mutex(): take the channel's mutex and keep it: for tests, a writer that dies inside send */
static PyObject *Ring_hold_mutex(Ring *self, PyObject *unused)
{
    (void)unused;
    if (lock_ring(self->h)) {
        PyErr_SetString(ring_error, "cannot lock the channel's mutex");
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyObject *Ring_fileno(Ring *self, PyObject *unused)
{
    (void)unused;
    return PyLong_FromLong(self->fifo_fd);
}

static PyObject *Ring_write_seq(Ring *self, void *closure)
{
    (void)closure;
    return PyLong_FromUnsignedLongLong(atomic_load(&self->h->write_seq));
}

static PyMethodDef Ring_methods[] = {
    {"join", (PyCFunction)Ring_join, METH_VARARGS, "join(flags, name) -> (slot, node_id, fifo_fd) | ('busy', pid)"},
    {"leave", (PyCFunction)Ring_leave, METH_NOARGS, "leave the channel (free the slot, close the FIFO)"},
    {"send", (PyCFunction)Ring_send, METH_O, "send(record) -> 0 published | 1 ring full"},
    {"recv", (PyCFunction)Ring_recv, METH_O, "recv(timeout|None) -> bytes of 0..64 frames"},
    {"recv_msgs", (PyCFunction)Ring_recv_msgs, METH_O, "recv_msgs(timeout|None) -> [Frame] (0..64)"},
    {"configure", (PyCFunction)Ring_configure, METH_VARARGS, "configure(cls, channel, peers, refresh)"},
    {"reap", (PyCFunction)Ring_reap, METH_NOARGS, "drop dead nodes that hold the ring; how many"},
    {"nodes", (PyCFunction)Ring_nodes, METH_NOARGS, "[(node_id, pid, name, flags, read_seq)] of the live nodes"},
    {"_hold_mutex", (PyCFunction)Ring_hold_mutex, METH_NOARGS, "for tests: take the mutex and never give it back"},
    {"fileno", (PyCFunction)Ring_fileno, METH_NOARGS, "the FIFO this node is woken through"},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Ring_getset[] = {
    {"write_seq", (getter)Ring_write_seq, NULL, "frames ever published on the channel", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject RingType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "hil.canbus._shm_native.Ring",
    .tp_basicsize = sizeof(Ring),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Ring_init,
    .tp_dealloc = (destructor)Ring_dealloc,
    .tp_methods = Ring_methods,
    .tp_getset = Ring_getset,
    .tp_doc = "Ring(path, fd): a shm CAN channel's file, mapped",
};

static PyMethodDef module_methods[] = {
    {"init", (PyCFunction)py_init, METH_VARARGS, "init(fd): size and lay out a new channel file"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef moduledef = {PyModuleDef_HEAD_INIT, "_shm_native", NULL, -1, module_methods,
                                       NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__shm_native(void)
{
    if (PyType_Ready(&RingType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&moduledef);
    if (!m)
        return NULL;
    ring_error = PyErr_NewException("hil.canbus._shm_native.RingError", PyExc_RuntimeError, NULL);
    Py_INCREF(&RingType);
    if (!ring_error || PyModule_AddObject(m, "RingError", ring_error) < 0 ||
        PyModule_AddObject(m, "Ring", (PyObject *)&RingType) < 0 || PyModule_AddIntConstant(m, "NSLOTS", NSLOTS) < 0 ||
        PyModule_AddIntConstant(m, "RING_FRAMES", RING_FRAMES) < 0 ||
        PyModule_AddIntConstant(m, "MAX_TAKE", MAX_TAKE) < 0 || PyModule_AddIntConstant(m, "F_READER", F_READER) < 0 ||
        PyModule_AddIntConstant(m, "F_ECHO", F_ECHO) < 0 || PyModule_AddIntConstant(m, "F_CLAIM", F_CLAIM) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    Py_INCREF(ring_error);
    return m;
}
