/* hil.canbus._mesh_native: the per-frame send and receive of a ``mesh:`` CAN channel in C
 * (hil/canbus/mesh.py is the design and the Python twin of every function here).
 *
 * Only the usual case is here; whatever is unusual answers "not here" and mesh.py goes its
 * Python way: a send lock found taken, a node that joined (the table's generation changed), a
 * receiver's full socket (back-pressure), a connection that closed or sent garbage, a record
 * out of order (the reorder heap stays in Python).
 *
 *   take(table_fd, table, gen, node_id, frames, n) -> (seq, record) | False | None
 *       flock(LOCK_EX|LOCK_NB) the table's file; None: the lock is taken (not held here).
 *       Under the lock: False if the generation is not ``gen`` (the lock stays held: mesh.py
 *       accepts the joiner and numbers the frame itself); else the next sequence number, its
 *       owner in the ring and the bus time, and the record built as mesh.py builds it: the
 *       lock stays held (mesh.py places the number in its own order before the unlock).
 *   send(table_fd, record, fds) -> None | [(index, errno), ...]
 *       Unlock, then write the record to each fd (MSG_DONTWAIT|MSG_NOSIGNAL); the fds it could
 *       not write to, by index: EAGAIN (owed: mesh.py waits for room) or another errno (gone).
 *   recv(fd, origin, expected, frames_fn, cls, channel, own_id, peers)
 *       -> None (nothing waiting) | False (closed, an error, not a mesh record: drop it)
 *       |  (seq, [Frame, ...]) when seq == expected (expected -1: never), built by
 *          frames_fn(frames, cls, channel, own_id, peers) (hil._wire_native.can_frames or its twin)
 *       |  (seq, frames bytes) otherwise, for the reorder heap.
 *       Every frame's origin is overwritten with ``origin``, the connection's node id.
 *   read_ready(events, origins, expected, ...) -> [(fd, result)]
 *       recv() on each ready connection of one epoll.poll() answer; True for the fds mesh.py reads.
 *   encode(msg, fd_allowed) -> 80-byte frame | None
 *       UnixSocketBus._encode for a frame it accepts; None leaves the frame (and its error) to it.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <errno.h>
#include <limits.h>
#include <string.h>
#include <sys/file.h>
#include <sys/socket.h>
#include <time.h>

/* mesh.py's layout: HEADER "<8sQQH6x" (32 bytes), SLOTS x SLOT "<HHI32s" (40), then the owner ring */
#define HEADER_SIZE 32
#define SLOTS 256
#define SLOT_SIZE 40
#define OWNERS 16384
#define OWNERS_AT (HEADER_SIZE + SLOTS * SLOT_SIZE)
#define TABLE_SIZE (OWNERS_AT + OWNERS * 8)
#define SEQ_AT 8
#define GEN_AT 16
#define FRAME_SIZE 80
#define MAX_FRAMES 64
#define SEQ_SIZE 8
#define BUF_SIZE (SEQ_SIZE + FRAME_SIZE * MAX_FRAMES + 1) /* +1: a longer record is seen as one */

static int as_int(PyObject *o) /* PyLong_AsInt is 3.13's */
{
    long v = PyLong_AsLong(o);
    if (v == -1 && PyErr_Occurred())
        return -1;
    if (v < INT_MIN || v > INT_MAX) {
        PyErr_SetString(PyExc_OverflowError, "a file descriptor out of range");
        return -1;
    }
    return (int)v;
}

static uint64_t get_le(const uint8_t *p, int n)
{
    uint64_t v = 0;
    for (int i = n - 1; i >= 0; i--)
        v = (v << 8) | p[i];
    return v;
}

static void put_le(uint8_t *p, uint64_t v, int n)
{
    for (int i = 0; i < n; i++, v >>= 8)
        p[i] = (uint8_t)v;
}

/* time.time() bit for bit: CPython takes the realtime clock in integer nanoseconds and divides
 * (pytime.c, _PyTime_AsSecondsDouble) */
static double bus_time(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    int64_t ns = (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
    if (ns % 1000000000 == 0)
        return (double)(ns / 1000000000);
    double d = (double)ns;
    return d / 1e9;
}

static PyObject *py_take(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "take(table_fd, table, gen, node_id, frames, n)");
        return NULL;
    }
    int fd = as_int(args[0]);
    if (fd == -1 && PyErr_Occurred())
        return NULL;
    unsigned long long gen = PyLong_AsUnsignedLongLong(args[2]);
    if (gen == (unsigned long long)-1 && PyErr_Occurred())
        return NULL;
    long nid = PyLong_AsLong(args[3]);
    long n = PyLong_AsLong(args[5]);
    if (PyErr_Occurred())
        return NULL;
    Py_buffer frames;
    if (PyObject_GetBuffer(args[4], &frames, PyBUF_SIMPLE) < 0)
        return NULL;
    if (n < 1 || n > MAX_FRAMES || frames.len != n * FRAME_SIZE || nid < 0 || nid > 0xFFFF) {
        PyBuffer_Release(&frames);
        PyErr_Format(PyExc_ValueError, "take: %ld frames in %zd bytes (node id %ld)", n, frames.len, nid);
        return NULL;
    }
    Py_buffer table;
    if (PyObject_GetBuffer(args[1], &table, PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&frames);
        return NULL;
    }
    PyObject *out = NULL;
    if (table.len != TABLE_SIZE) {
        PyErr_Format(PyExc_ValueError, "take: the table is %zd bytes, not %d", table.len, TABLE_SIZE);
        goto done;
    }
    int rc;
    do
        rc = flock(fd, LOCK_EX | LOCK_NB);
    while (rc < 0 && errno == EINTR);
    if (rc < 0) {
        if (errno == EWOULDBLOCK) {
            out = Py_NewRef(Py_None);
        } else {
            PyErr_SetFromErrno(PyExc_OSError);
        }
        goto done;
    }
    uint8_t *mp = table.buf;
    if (get_le(mp + GEN_AT, 8) != gen) {
        out = Py_NewRef(Py_False); /* held: mesh.py takes the joiner's connection, then numbers */
        goto done;
    }
    uint64_t seq = get_le(mp + SEQ_AT, 8) + 1;
    put_le(mp + SEQ_AT, seq, 8);
    put_le(mp + OWNERS_AT + 8 * (seq % OWNERS), seq << 16 | (uint64_t)nid, 8);
    double now = bus_time();
    uint64_t now_bits;
    memcpy(&now_bits, &now, 8);
    PyObject *record = PyBytes_FromStringAndSize(NULL, SEQ_SIZE + frames.len);
    if (!record) {
        flock(fd, LOCK_UN);
        goto done;
    }
    uint8_t *r = (uint8_t *)PyBytes_AS_STRING(record);
    put_le(r, seq, 8);
    memcpy(r + SEQ_SIZE, frames.buf, frames.len);
    for (long i = 0; i < n; i++) { /* each frame's stamp: the bus time, the sender's node id */
        put_le(r + SEQ_SIZE + i * FRAME_SIZE, now_bits, 8);
        put_le(r + SEQ_SIZE + i * FRAME_SIZE + 8, (uint64_t)nid, 2);
    }
    PyObject *s = PyLong_FromUnsignedLongLong(seq);
    if (!s) {
        Py_DECREF(record);
        flock(fd, LOCK_UN);
        goto done;
    }
    out = PyTuple_Pack(2, s, record);
    Py_DECREF(s);
    Py_DECREF(record);
    if (!out)
        flock(fd, LOCK_UN);
done:
    PyBuffer_Release(&table);
    PyBuffer_Release(&frames);
    return out;
}

static PyObject *py_send(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 3 || !PyBytes_Check(args[1]) || !PyTuple_Check(args[2])) {
        PyErr_SetString(PyExc_TypeError, "send(table_fd, record: bytes, fds: tuple)");
        return NULL;
    }
    int fd = as_int(args[0]);
    if (fd == -1 && PyErr_Occurred())
        return NULL;
    PyObject *fds = args[2];
    Py_ssize_t k = PyTuple_GET_SIZE(fds);
    int peer_fds[256];
    if (k > 256) {
        PyErr_SetString(PyExc_ValueError, "send: more than 256 receivers");
        return NULL;
    }
    for (Py_ssize_t i = 0; i < k; i++) {
        peer_fds[i] = as_int(PyTuple_GET_ITEM(fds, i));
        if (peer_fds[i] == -1 && PyErr_Occurred())
            return NULL;
    }
    const char *rec = PyBytes_AS_STRING(args[1]);
    Py_ssize_t len = PyBytes_GET_SIZE(args[1]);
    flock(fd, LOCK_UN); /* before the writes: the receiver they wake never finds the lock taken */
    int failed_at[256], failed_errno[256], nfailed = 0;
    for (Py_ssize_t i = 0; i < k; i++) {
        ssize_t w;
        do
            w = send(peer_fds[i], rec, (size_t)len, MSG_DONTWAIT | MSG_NOSIGNAL);
        while (w < 0 && errno == EINTR);
        if (w < 0) {
            failed_at[nfailed] = (int)i;
            failed_errno[nfailed++] = errno == EWOULDBLOCK ? EAGAIN : errno;
        }
    }
    if (!nfailed)
        Py_RETURN_NONE;
    PyObject *out = PyList_New(nfailed);
    if (!out)
        return NULL;
    for (int j = 0; j < nfailed; j++) {
        PyObject *item = Py_BuildValue("(ii)", failed_at[j], failed_errno[j]);
        if (!item) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, j, item);
    }
    return out;
}

/* One record of fd, as recv() answers (a new reference; NULL with an exception). *expected is
 * the next number in order, -1 while the reorder heap holds records: updated as mesh.py updates
 * its own (seq + 1 after an in-order record, -1 once one goes to the heap). */
static PyObject *read_record(int fd, long origin, long long *expected, PyObject *const *build)
{
    uint8_t buf[BUF_SIZE];
    ssize_t n;
    for (;;) {
        n = recv(fd, buf, sizeof buf, MSG_DONTWAIT);
        if (n >= 0 || errno != EINTR)
            break;
        if (PyErr_CheckSignals() < 0) /* as socket.recv: a handler that raises ends the call */
            return NULL;
    }
    if (n < 0) {
        if (errno == EAGAIN || errno == EWOULDBLOCK)
            Py_RETURN_NONE;
        Py_RETURN_FALSE; /* a reset connection: dropped */
    }
    if (n <= SEQ_SIZE || (n - SEQ_SIZE) % FRAME_SIZE || n >= BUF_SIZE)
        Py_RETURN_FALSE; /* it left (0 bytes), or not our protocol: refused rather than corrupt the bus */
    for (ssize_t off = SEQ_SIZE + 8; off < n; off += FRAME_SIZE)
        put_le(buf + off, (uint64_t)origin, 2); /* the connection's node id, not the sender's word */
    uint64_t seq = get_le(buf, 8);
    PyObject *frames = PyBytes_FromStringAndSize((const char *)buf + SEQ_SIZE, n - SEQ_SIZE);
    if (!frames)
        return NULL;
    PyObject *got = frames;
    if (*expected >= 0 && seq == (uint64_t)*expected) {
        /* build = frames_fn, cls, channel, own_id, peers */
        PyObject *call[5] = {frames, build[1], build[2], build[3], build[4]};
        got = PyObject_Vectorcall(build[0], call, 5, NULL);
        Py_DECREF(frames);
        if (!got)
            return NULL;
        *expected = (long long)seq + 1;
    } else {
        *expected = -1;
    }
    PyObject *s = PyLong_FromUnsignedLongLong(seq);
    if (!s) {
        Py_DECREF(got);
        return NULL;
    }
    PyObject *out = PyTuple_Pack(2, s, got);
    Py_DECREF(s);
    Py_DECREF(got);
    return out;
}

static PyObject *py_recv(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "recv(fd, origin, expected, frames_fn, cls, channel, own_id, peers)");
        return NULL;
    }
    int fd = as_int(args[0]);
    long origin = PyLong_AsLong(args[1]);
    long long expected = PyLong_AsLongLong(args[2]);
    if (PyErr_Occurred())
        return NULL;
    return read_record(fd, origin, &expected, args + 3);
}

/* read_ready(events, origins, expected, frames_fn, cls, channel, own_id, peers) -> [(fd, result)]:
 * for each (fd, mask) of an epoll.poll() answer, in its order, one record of each connection that
 * origins ({fd: node id}: the connections whose hello came) holds, each result as recv() gives
 * it; True for an fd that is mesh.py's (the listener, a connection before its hello, fileno()'s
 * pipe). The caller holds the io lock, as around its own reads. */
static PyObject *py_read_ready(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 8 || !PyList_Check(args[0]) || !PyDict_Check(args[1])) {
        PyErr_SetString(PyExc_TypeError, "read_ready(events: list, origins: dict, expected, frames_fn, cls, channel, "
                                         "own_id, peers)");
        return NULL;
    }
    long long expected = PyLong_AsLongLong(args[2]);
    if (PyErr_Occurred())
        return NULL;
    Py_ssize_t k = PyList_GET_SIZE(args[0]);
    PyObject *out = PyList_New(k);
    if (!out)
        return NULL;
    for (Py_ssize_t i = 0; i < k; i++) {
        PyObject *ev = PyList_GET_ITEM(args[0], i);
        if (!PyTuple_Check(ev) || PyTuple_GET_SIZE(ev) != 2) {
            PyErr_SetString(PyExc_TypeError, "read_ready: events are (fd, mask) pairs");
            goto fail;
        }
        PyObject *key = PyTuple_GET_ITEM(ev, 0);
        PyObject *origin = PyDict_GetItemWithError(args[1], key); /* borrowed */
        PyObject *got;
        if (origin) {
            int fd = as_int(key);
            long o = PyLong_AsLong(origin);
            got = PyErr_Occurred() ? NULL : read_record(fd, o, &expected, args + 3);
        } else {
            got = PyErr_Occurred() ? NULL : Py_NewRef(Py_True);
        }
        if (!got)
            goto fail;
        PyObject *item = PyTuple_Pack(2, key, got);
        Py_DECREF(got);
        if (!item)
            goto fail;
        PyList_SET_ITEM(out, i, item);
    }
    return out;
fail:
    Py_DECREF(out); /* only on an exception (no memory): records already read go with it */
    return NULL;
}

/* encode(msg, fd_allowed) -> the 80-byte frame (stamp zero) | None: UnixSocketBus._encode (mesh.py's
 * _encode, its twin) for a frame it accepts; None for anything it would refuse or that is not of
 * the plain types (bytes or bytearray data, int id and dlc): mesh.py's _encode then raises its
 * error, or encodes it. */
enum { F_EXTENDED = 0x01, F_REMOTE = 0x02, F_ERROR = 0x04, F_FD = 0x08, F_BRS = 0x10, F_ESI = 0x20 };
static PyObject *s_data, *s_arbitration_id, *s_is_extended_id, *s_is_fd, *s_is_remote_frame, *s_is_error_frame,
    *s_bitrate_switch, *s_error_state_indicator, *s_dlc;

static int truth(PyObject *msg, PyObject *name)
{
    PyObject *v = PyObject_GetAttr(msg, name);
    if (!v)
        return -1;
    int t = PyObject_IsTrue(v);
    Py_DECREF(v);
    return t;
}

static int fd_length_ok(Py_ssize_t n)
{
    return n <= 8 || n == 12 || n == 16 || n == 20 || n == 24 || n == 32 || n == 48 || n == 64;
}

static PyObject *py_encode(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "encode(msg, fd_allowed)");
        return NULL;
    }
    PyObject *msg = args[0];
    int fd_allowed = PyObject_IsTrue(args[1]);
    if (fd_allowed < 0)
        return NULL;
    uint8_t f[FRAME_SIZE];
    memset(f, 0, sizeof f);
    PyObject *data = PyObject_GetAttr(msg, s_data), *arb_obj = NULL;
    if (!data)
        return NULL;
    const char *bytes = NULL;
    Py_ssize_t n = 0;
    if (PyBytes_Check(data)) {
        bytes = PyBytes_AS_STRING(data);
        n = PyBytes_GET_SIZE(data);
    } else if (PyByteArray_Check(data)) {
        bytes = PyByteArray_AS_STRING(data);
        n = PyByteArray_GET_SIZE(data);
    } else if (data != Py_None) {
        goto python; /* another type: _encode's way, whatever it makes of it */
    }
    arb_obj = PyObject_GetAttr(msg, s_arbitration_id);
    if (!arb_obj)
        goto fail;
    if (!PyLong_CheckExact(arb_obj))
        goto python;
    int overflow;
    long long arb = PyLong_AsLongLongAndOverflow(arb_obj, &overflow);
    if (overflow || (arb == -1 && PyErr_Occurred()))
        goto python;
    unsigned flags = 0;
    int t;
    if ((t = truth(msg, s_is_extended_id)) < 0)
        goto fail;
    if (t) {
        flags |= F_EXTENDED;
        if (arb < 0 || arb > 0x1FFFFFFF)
            goto python;
    } else if (arb < 0 || arb > 0x7FF) {
        goto python;
    }
    int remote = truth(msg, s_is_remote_frame);
    if (remote < 0 || (t = truth(msg, s_is_fd)) < 0)
        goto fail;
    if (t) {
        if (!fd_allowed || n > 64 || !fd_length_ok(n) || remote)
            goto python;
        flags |= F_FD;
        if ((t = truth(msg, s_bitrate_switch)) < 0)
            goto fail;
        if (t)
            flags |= F_BRS;
        if ((t = truth(msg, s_error_state_indicator)) < 0)
            goto fail;
        if (t)
            flags |= F_ESI;
    } else if (n > 8) {
        goto python;
    }
    unsigned length;
    if (remote) {
        flags |= F_REMOTE;
        PyObject *dlc = PyObject_GetAttr(msg, s_dlc);
        if (!dlc)
            goto fail;
        long d = PyLong_CheckExact(dlc) ? PyLong_AsLong(dlc) : -1;
        Py_DECREF(dlc);
        if (PyErr_Occurred())
            goto fail;
        if (d < 0 || d > 8)
            goto python;
        length = (unsigned)d;
    } else {
        if ((t = truth(msg, s_is_error_frame)) < 0)
            goto fail;
        if (t)
            flags |= F_ERROR;
        length = (unsigned)n;
        if (n)
            memcpy(f + 16, bytes, (size_t)n);
    }
    f[10] = (uint8_t)flags;
    f[11] = (uint8_t)length;
    put_le(f + 12, (uint64_t)arb, 4);
    Py_DECREF(data);
    Py_DECREF(arb_obj);
    return PyBytes_FromStringAndSize((const char *)f, FRAME_SIZE);
python:
    Py_DECREF(data);
    Py_XDECREF(arb_obj);
    PyErr_Clear();
    Py_RETURN_NONE;
fail:
    Py_DECREF(data);
    Py_XDECREF(arb_obj);
    return NULL;
}

static PyMethodDef methods[] = {
    {"take", (PyCFunction)(void (*)(void))py_take, METH_FASTCALL,
     "take(table_fd, table, gen, node_id, frames, n) -> (seq, record) | False | None (see the module's comment)"},
    {"send", (PyCFunction)(void (*)(void))py_send, METH_FASTCALL,
     "send(table_fd, record, fds) -> None | [(index, errno)]: unlock, then write to each fd"},
    {"recv", (PyCFunction)(void (*)(void))py_recv, METH_FASTCALL,
     "recv(fd, origin, expected, frames_fn, cls, channel, own_id, peers) -> None | False | (seq, frames)"},
    {"read_ready", (PyCFunction)(void (*)(void))py_read_ready, METH_FASTCALL,
     "read_ready(events, origins, expected, frames_fn, cls, channel, own_id, peers) -> [(fd, result)]"},
    {"encode", (PyCFunction)(void (*)(void))py_encode, METH_FASTCALL,
     "encode(msg, fd_allowed) -> 80-byte frame | None (None: mesh.py's _encode decides)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_mesh_native", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__mesh_native(void)
{
#define INTERN(v) if (!s_##v && !(s_##v = PyUnicode_InternFromString(#v))) return NULL
    INTERN(data); INTERN(arbitration_id); INTERN(is_extended_id); INTERN(is_fd); INTERN(is_remote_frame);
    INTERN(is_error_frame); INTERN(bitrate_switch); INTERN(error_state_indicator); INTERN(dlc);
#undef INTERN
    PyObject *m = PyModule_Create(&module);
    if (!m)
        return NULL;
    if (PyModule_AddIntConstant(m, "TABLE_SIZE", TABLE_SIZE) < 0 || PyModule_AddIntConstant(m, "OWNERS_AT", OWNERS_AT) < 0
        || PyModule_AddIntConstant(m, "OWNERS", OWNERS) < 0 || PyModule_AddIntConstant(m, "FRAME_SIZE", FRAME_SIZE) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
