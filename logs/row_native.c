/* logs._row_native: the Recorder's per-message hot path in C.
 *
 * One ChannelState per recorded channel. row(t, *values) packs a protobuf row from positional
 * values exactly as logs.protorow.RowCodec.pack does (every field present: the fixed-size fields
 * in field-number order as tag + little-endian double / sfixed64 / one bool byte, then the
 * strings in field-number order as tag + varint length + UTF-8) and appends the MCAP Message
 * record (opcode, record length, channel id, sequence, log time, publish time, data) to the
 * ChunkedWriter's chunk buffer (a bytearray) and its message index (dict channel id ->
 * [log time, offset, ...]), as logs.mcap_writer.ChunkedWriter.add_message does. Anything it does
 * not handle itself (a value not of exactly its field's type, a time that is not a float or goes
 * back, a closed recorder) goes to the recorder's Python path, which writes it or raises the
 * error write() raises. The pure-Python twin is logs.rowwriter.PyChannelState: the same bytes,
 * checked by tests/test_logs_row_writer.py.
 *
 * Also pose_in_frame and frame_transform: the Foxglove messages logs.scene records each step,
 * the bytes of logs.scene._Packer (its Python twin), and path_points: the points of /scene's paths.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>
#include <string.h>
#include <stdint.h>

enum { K_DOUBLE = 0, K_INT = 1, K_BOOL = 2, K_STR = 3 };

#define HEAD_SIZE 31 /* opcode u8, length u64, channel u16, sequence u32, log u64, publish u64 */
#define MAX_TAG 5

typedef struct {
    PyObject_HEAD
    PyObject *buf;       /* bytearray: the open chunk's records */
    PyObject *index;     /* dict: channel id -> [log time, offset, ...] of the open chunk */
    PyObject *channel_obj;
    PyObject *recorder;  /* weakref to the Recorder (its slow paths and flush), or None */
    PyObject *live;      /* the sinks' log(data, log_ns), or None */
    PyObject *topic;
    unsigned int channel_id;
    long long seq;
    long long last_ns;
    long long nonfinite;
    Py_ssize_t chunk_size;
    int closed;
    Py_ssize_t nfields;
    unsigned char *kinds;
    unsigned char (*tags)[MAX_TAG];
    unsigned char *taglen;
    Py_ssize_t fixed_size; /* bytes of the fixed-size part of a row */
} State;

static inline void put_u16(unsigned char *p, uint16_t v) { p[0] = v; p[1] = v >> 8; }
static inline void put_u32(unsigned char *p, uint32_t v) { for (int i = 0; i < 4; i++) p[i] = v >> (8 * i); }
static inline void put_u64(unsigned char *p, uint64_t v) { for (int i = 0; i < 8; i++) p[i] = v >> (8 * i); }

static inline int varint_len(uint64_t n) { int k = 1; while (n > 0x7F) { n >>= 7; k++; } return k; }
static inline unsigned char *put_varint(unsigned char *p, uint64_t n) {
    while (n > 0x7F) { *p++ = (unsigned char)((n & 0x7F) | 0x80); n >>= 7; }
    *p++ = (unsigned char)n;
    return p;
}

/* round(t * 1e9) as Python's round() of a float (half to even), or -1 if it cannot be one. */
static inline int log_time(PyObject *t, long long *out) {
    if (!PyFloat_CheckExact(t)) return -1;
    double p = PyFloat_AS_DOUBLE(t) * 1e9;
    if (!isfinite(p) || p < -9.2e18 || p > 9.2e18) return -1;
    double r = round(p);
    if (fabs(p - r) == 0.5) r = 2.0 * round(p / 2.0);
    *out = (long long)r;
    return 0;
}

static int State_traverse(State *self, visitproc visit, void *arg) {
    Py_VISIT(self->buf); Py_VISIT(self->index); Py_VISIT(self->channel_obj);
    Py_VISIT(self->recorder); Py_VISIT(self->live); Py_VISIT(self->topic);
    return 0;
}

static int State_clear(State *self) {
    Py_CLEAR(self->buf); Py_CLEAR(self->index); Py_CLEAR(self->channel_obj);
    Py_CLEAR(self->recorder); Py_CLEAR(self->live); Py_CLEAR(self->topic);
    return 0;
}

static void State_dealloc(State *self) {
    PyObject_GC_UnTrack(self);
    State_clear(self);
    PyMem_Free(self->kinds); PyMem_Free(self->tags); PyMem_Free(self->taglen);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* ChannelState(channel_id, topic, buf, index, chunk_size, recorder_ref, kinds=(), tags=()) */
static int State_init(State *self, PyObject *args, PyObject *kw) {
    static char *names[] = {"channel_id", "topic", "buf", "index", "chunk_size", "recorder", "kinds", "tags", NULL};
    unsigned int channel_id;
    PyObject *topic, *buf, *index, *recorder, *kinds = NULL, *tags = NULL;
    Py_ssize_t chunk_size;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "IUO!O!nO|OO", names, &channel_id, &topic, &PyByteArray_Type, &buf,
                                     &PyDict_Type, &index, &chunk_size, &recorder, &kinds, &tags))
        return -1;
    if (channel_id > 0xFFFF) { PyErr_SetString(PyExc_ValueError, "channel id must fit in 16 bits"); return -1; }
    PyObject *kt = kinds ? PySequence_Tuple(kinds) : PyTuple_New(0);
    PyObject *tt = tags ? PySequence_Tuple(tags) : PyTuple_New(0);
    if (kt == NULL || tt == NULL) goto fail;
    Py_ssize_t n = PyTuple_GET_SIZE(kt);
    if (PyTuple_GET_SIZE(tt) != n) {
        PyErr_SetString(PyExc_ValueError, "kinds and tags must have the same length");
        goto fail;
    }
    PyMem_Free(self->kinds); PyMem_Free(self->tags); PyMem_Free(self->taglen);
    self->kinds = PyMem_Malloc(n + 1);
    self->tags = PyMem_Malloc((n + 1) * MAX_TAG);
    self->taglen = PyMem_Malloc(n + 1);
    self->nfields = 0;
    if (!self->kinds || !self->tags || !self->taglen) { PyErr_NoMemory(); goto fail; }
    self->fixed_size = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        long k = PyLong_AsLong(PyTuple_GET_ITEM(kt, i));
        if (k == -1 && PyErr_Occurred()) goto fail;
        if (k < K_DOUBLE || k > K_STR) { PyErr_Format(PyExc_ValueError, "kind %ld is not 0..3", k); goto fail; }
        PyObject *tag = PyTuple_GET_ITEM(tt, i);
        if (!PyBytes_Check(tag) || PyBytes_GET_SIZE(tag) < 1 || PyBytes_GET_SIZE(tag) > MAX_TAG) {
            PyErr_SetString(PyExc_ValueError, "a tag must be bytes of 1 to 5 bytes");
            goto fail;
        }
        self->kinds[i] = (unsigned char)k;
        self->taglen[i] = (unsigned char)PyBytes_GET_SIZE(tag);
        memcpy(self->tags[i], PyBytes_AS_STRING(tag), self->taglen[i]);
        if (k != K_STR) self->fixed_size += self->taglen[i] + (k == K_BOOL ? 1 : 8);
    }
    self->nfields = n;
    Py_DECREF(kt); Py_DECREF(tt);
    self->channel_id = channel_id;
    self->chunk_size = chunk_size;
    self->seq = self->last_ns = self->nonfinite = 0;
    self->closed = 0;
    Py_XSETREF(self->channel_obj, PyLong_FromUnsignedLong(channel_id));
    if (self->channel_obj == NULL) return -1;
    Py_INCREF(topic); Py_XSETREF(self->topic, topic);
    Py_INCREF(buf); Py_XSETREF(self->buf, buf);
    Py_INCREF(index); Py_XSETREF(self->index, index);
    Py_INCREF(recorder); Py_XSETREF(self->recorder, recorder);
    Py_INCREF(Py_None); Py_XSETREF(self->live, Py_None);
    return 0;
fail:
    Py_XDECREF(kt); Py_XDECREF(tt);
    return -1;
}

/* The recorder behind the weakref, or NULL with an error set. */
static PyObject *get_recorder(State *self) {
    PyObject *rec = NULL;
    if (self->recorder != Py_None) rec = PyObject_CallNoArgs(self->recorder);
    if (rec == NULL || rec == Py_None) {
        Py_XDECREF(rec);
        if (!PyErr_Occurred())
            PyErr_Format(PyExc_ValueError, "topic %R: its recorder is gone", self->topic);
        return NULL;
    }
    return rec;
}

/* recorder.<method>(topic, *args): the Python path of a call the C path does not handle. */
static PyObject *slow(State *self, const char *method, PyObject *const *args, Py_ssize_t nargs) {
    PyObject *rec = get_recorder(self);
    if (rec == NULL) return NULL;
    PyObject *fn = PyObject_GetAttrString(rec, method);
    Py_DECREF(rec);
    if (fn == NULL) return NULL;
    PyObject *tup = PyTuple_New(nargs + 1);
    if (tup == NULL) { Py_DECREF(fn); return NULL; }
    Py_INCREF(self->topic);
    PyTuple_SET_ITEM(tup, 0, self->topic);
    for (Py_ssize_t i = 0; i < nargs; i++) { Py_INCREF(args[i]); PyTuple_SET_ITEM(tup, i + 1, args[i]); }
    PyObject *res = PyObject_Call(fn, tup, NULL);
    Py_DECREF(fn); Py_DECREF(tup);
    return res;
}

/* Room for one message of `size` data bytes at the chunk's end: its offset, or -1 (error set). */
static Py_ssize_t reserve(State *self, Py_ssize_t size) {
    Py_ssize_t at = PyByteArray_GET_SIZE(self->buf);
    if (PyByteArray_Resize(self->buf, at + HEAD_SIZE + size) < 0) return -1;
    return at;
}

/* Everything after the bytes are in place: head, index, counters, live sinks, chunk flush. */
static PyObject *finish_message(State *self, Py_ssize_t at, Py_ssize_t size, long long log_ns, long long pub_ns) {
    unsigned char *p = (unsigned char *)PyByteArray_AS_STRING(self->buf) + at;
    p[0] = 0x05; /* Opcode.MESSAGE */
    put_u64(p + 1, (uint64_t)(HEAD_SIZE - 9 + size));
    put_u16(p + 9, (uint16_t)self->channel_id);
    put_u32(p + 11, (uint32_t)self->seq);
    put_u64(p + 15, (uint64_t)log_ns);
    put_u64(p + 23, (uint64_t)pub_ns);
    PyObject *list = PyDict_GetItemWithError(self->index, self->channel_obj);
    if (list == NULL) {
        if (PyErr_Occurred()) return NULL;
        list = PyList_New(0);
        if (list == NULL) return NULL;
        int r = PyDict_SetItem(self->index, self->channel_obj, list);
        Py_DECREF(list);
        if (r < 0) return NULL;
    }
    PyObject *a = PyLong_FromLongLong(log_ns), *b = PyLong_FromSsize_t(at);
    if (a == NULL || b == NULL || PyList_Append(list, a) < 0 || PyList_Append(list, b) < 0) {
        Py_XDECREF(a); Py_XDECREF(b);
        return NULL;
    }
    Py_DECREF(a); Py_DECREF(b);
    self->seq += 1;
    self->last_ns = log_ns;
    if (self->live != NULL && self->live != Py_None) {
        PyObject *data = PyBytes_FromStringAndSize(PyByteArray_AS_STRING(self->buf) + at + HEAD_SIZE, size);
        if (data == NULL) return NULL;
        PyObject *ns = PyLong_FromLongLong(log_ns);
        if (ns == NULL) { Py_DECREF(data); return NULL; }
        PyObject *r = PyObject_CallFunctionObjArgs(self->live, data, ns, NULL);
        Py_DECREF(data); Py_DECREF(ns);
        if (r == NULL) return NULL;
        Py_DECREF(r);
    }
    if (PyByteArray_GET_SIZE(self->buf) >= self->chunk_size) {
        PyObject *rec = get_recorder(self);
        if (rec == NULL) return NULL;
        PyObject *r = PyObject_CallMethod(rec, "flush", NULL);
        Py_DECREF(rec);
        if (r == NULL) return NULL;
        Py_DECREF(r);
    }
    Py_RETURN_NONE;
}

/* row(t, *values): one row of every field, positional, in field order. */
static PyObject *State_row(State *self, PyObject *const *args, Py_ssize_t nargs) {
    long long log_ns;
    if (self->closed || nargs != self->nfields + 1 || log_time(args[0], &log_ns) < 0 || log_ns < self->last_ns)
        return slow(self, "_row_slow", args, nargs);
    PyObject *const *values = args + 1;
    Py_ssize_t n = self->nfields, size = self->fixed_size;
    /* first pass: exact types, and the strings' sizes */
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = values[i];
        switch (self->kinds[i]) {
        case K_DOUBLE: if (!PyFloat_CheckExact(v)) goto slow_path; break;
        case K_INT: if (!PyLong_CheckExact(v)) goto slow_path; break;
        case K_BOOL: if (!PyBool_Check(v)) goto slow_path; break;
        default: {
            if (!PyUnicode_CheckExact(v)) goto slow_path;
            Py_ssize_t len;
            if (PyUnicode_AsUTF8AndSize(v, &len) == NULL) { PyErr_Clear(); goto slow_path; }
            size += self->taglen[i] + varint_len((uint64_t)len) + len;
        }
        }
    }
    /* the ints before anything is written: one out of int64 range is write()'s error */
    for (Py_ssize_t i = 0; i < n; i++) {
        if (self->kinds[i] == K_INT) {
            int overflow;
            PyLong_AsLongLongAndOverflow(values[i], &overflow);
            if (overflow) goto slow_path;
        }
    }
    Py_ssize_t at = reserve(self, size);
    if (at < 0) return NULL;
    unsigned char *p = (unsigned char *)PyByteArray_AS_STRING(self->buf) + at + HEAD_SIZE;
    long long bad = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        unsigned char k = self->kinds[i];
        if (k == K_STR) continue;
        memcpy(p, self->tags[i], self->taglen[i]);
        p += self->taglen[i];
        if (k == K_DOUBLE) {
            double d = PyFloat_AS_DOUBLE(values[i]);
            if (!isfinite(d)) bad++;
            uint64_t u;
            memcpy(&u, &d, 8);
            put_u64(p, u);
            p += 8;
        } else if (k == K_INT) {
            int overflow;
            long long q = PyLong_AsLongLongAndOverflow(values[i], &overflow);
            put_u64(p, (uint64_t)q);
            p += 8;
        } else {
            *p++ = values[i] == Py_True;
        }
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        if (self->kinds[i] != K_STR) continue;
        Py_ssize_t len;
        const char *s = PyUnicode_AsUTF8AndSize(values[i], &len); /* cached by the first pass */
        memcpy(p, self->tags[i], self->taglen[i]);
        p += self->taglen[i];
        p = put_varint(p, (uint64_t)len);
        memcpy(p, s, len);
        p += len;
    }
    self->nonfinite += bad;
    return finish_message(self, at, size, log_ns, log_ns);
slow_path:
    return slow(self, "_row_slow", args, nargs);
}

/* encoded(t, data): one message already encoded (write_encoded's hot path). */
static PyObject *State_encoded(State *self, PyObject *const *args, Py_ssize_t nargs) {
    long long log_ns;
    if (self->closed || nargs != 2 || !PyBytes_CheckExact(args[1]) || log_time(args[0], &log_ns) < 0
        || log_ns < self->last_ns)
        return slow(self, "_encoded_slow", args, nargs);
    Py_ssize_t size = PyBytes_GET_SIZE(args[1]);
    Py_ssize_t at = reserve(self, size);
    if (at < 0) return NULL;
    memcpy(PyByteArray_AS_STRING(self->buf) + at + HEAD_SIZE, PyBytes_AS_STRING(args[1]), size);
    return finish_message(self, at, size, log_ns, log_ns);
}

/* append(log_ns, data, publish_ns): a message the recorder's Python path encoded and checked. */
static PyObject *State_append(State *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) { PyErr_SetString(PyExc_TypeError, "append(log_ns, data, publish_ns)"); return NULL; }
    long long log_ns = PyLong_AsLongLong(args[0]);
    if (log_ns == -1 && PyErr_Occurred()) return NULL;
    long long pub_ns = PyLong_AsLongLong(args[2]);
    if (pub_ns == -1 && PyErr_Occurred()) return NULL;
    if (log_ns < 0 || pub_ns < 0) {
        PyErr_Format(PyExc_ValueError, "topic %R: log time %lld ns and publish time %lld ns must be >= 0",
                     self->topic, log_ns, pub_ns);
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[1], &view, PyBUF_SIMPLE) < 0) return NULL;
    Py_ssize_t at = reserve(self, view.len);
    if (at < 0) { PyBuffer_Release(&view); return NULL; }
    memcpy(PyByteArray_AS_STRING(self->buf) + at + HEAD_SIZE, view.buf, view.len);
    Py_ssize_t size = view.len;
    PyBuffer_Release(&view);
    return finish_message(self, at, size, log_ns, pub_ns);
}

/* open(channel_id): the channel is registered in the file under this id: messages may come. */
static PyObject *State_open(State *self, PyObject *arg) {
    unsigned long id = PyLong_AsUnsignedLong(arg);
    if (id == (unsigned long)-1 && PyErr_Occurred()) return NULL;
    if (id > 0xFFFF) { PyErr_SetString(PyExc_ValueError, "channel id must fit in 16 bits"); return NULL; }
    PyObject *obj = PyLong_FromUnsignedLong(id);
    if (obj == NULL) return NULL;
    Py_XSETREF(self->channel_obj, obj);
    self->channel_id = (unsigned int)id;
    self->closed = 0;
    Py_RETURN_NONE;
}

static PyMethodDef State_methods[] = {
    {"open", (PyCFunction)State_open, METH_O, "open(channel_id): registered under this id"},
    {"row", (PyCFunction)(void (*)(void))State_row, METH_FASTCALL,
     "row(t, *values): one row of every field, in field order"},
    {"encoded", (PyCFunction)(void (*)(void))State_encoded, METH_FASTCALL,
     "encoded(t, data): one message already encoded"},
    {"append", (PyCFunction)(void (*)(void))State_append, METH_FASTCALL,
     "append(log_ns, data, publish_ns): one message, checked and encoded"},
    {NULL, NULL, 0, NULL}};

static PyMemberDef State_members[] = {
    {"seq", T_LONGLONG, offsetof(State, seq), 0, "messages written on the channel"},
    {"last_ns", T_LONGLONG, offsetof(State, last_ns), 0, "log time of the last message"},
    {"nonfinite", T_LONGLONG, offsetof(State, nonfinite), 0, "non-finite floats written by row()"},
    {"closed", T_INT, offsetof(State, closed), 0, "1: the recorder is closed (row() goes to the Python path)"},
    {"live", T_OBJECT, offsetof(State, live), 0, "the sinks' log(data, log_ns), or None"},
    {"channel_id", T_UINT, offsetof(State, channel_id), READONLY, "the MCAP channel id"},
    {"topic", T_OBJECT, offsetof(State, topic), READONLY, "the topic"},
    {NULL}};

static PyTypeObject StateType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "logs._row_native.ChannelState",
    .tp_basicsize = sizeof(State),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "One channel's sequence, times and row layout; appends its messages to the chunk.",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)State_init,
    .tp_dealloc = (destructor)State_dealloc,
    .tp_traverse = (traverseproc)State_traverse,
    .tp_clear = (inquiry)State_clear,
    .tp_methods = State_methods,
    .tp_members = State_members,
};

/* -- Foxglove's per-step messages (logs.scene._Packer's bytes, field numbers as foxglove-sdk's) -- */

static const unsigned char WORLD_FRAME[] = {0x12, 5, 'w', 'o', 'r', 'l', 'd'}; /* PoseInFrame.frame_id */
static const unsigned char TF_FRAMES[] = {0x12, 5, 'w', 'o', 'r', 'l', 'd',
                                          0x1A, 9, 'b', 'a', 's', 'e', '_', 'l', 'i', 'n', 'k'};
static const unsigned char POSE_HEAD[] = {0x1A, 2 + 27 + 2 + 36, 0x0A, 27}; /* pose { position { */

static inline unsigned char *put_double_field(unsigned char *p, unsigned char tag, double d) {
    uint64_t u;
    memcpy(&u, &d, 8);
    *p++ = tag;
    put_u64(p, u);
    return p + 8;
}

/* google.protobuf.Timestamp {seconds, nanos} of t (field 1 of both messages): -1 if t is not a
 * float of a time >= 0 (the Python packer's domain) */
static Py_ssize_t put_stamp(unsigned char *p, PyObject *t) {
    long long ns;
    if (log_time(t, &ns) < 0 || ns < 0) return -1;
    unsigned char body[24], *q = body;
    *q++ = 0x08;
    q = put_varint(q, (uint64_t)(ns / 1000000000LL));
    *q++ = 0x10;
    q = put_varint(q, (uint64_t)(ns % 1000000000LL));
    p[0] = 0x0A;
    p[1] = (unsigned char)(q - body);
    memcpy(p + 2, body, q - body);
    return 2 + (q - body);
}

static int pose_args(PyObject *const *args, Py_ssize_t nargs, double *x, double *y, double *psi) {
    if (nargs != 4) { PyErr_SetString(PyExc_TypeError, "expected (t, x, y, psi)"); return -1; }
    *x = PyFloat_AsDouble(args[1]);
    *y = PyFloat_AsDouble(args[2]);
    *psi = PyFloat_AsDouble(args[3]);
    return PyErr_Occurred() ? -1 : 0;
}

/* Vector3 {x, y, 0} (27 bytes); the quaternion's tag and length go between when wanted */
static unsigned char *put_vec(unsigned char *p, double x, double y) {
    p = put_double_field(p, 0x09, x);
    p = put_double_field(p, 0x11, y);
    return put_double_field(p, 0x19, 0.0);
}

static unsigned char *put_quat(unsigned char *p, double psi) {
    p = put_double_field(p, 0x09, 0.0);
    p = put_double_field(p, 0x11, 0.0);
    p = put_double_field(p, 0x19, sin(psi / 2));
    return put_double_field(p, 0x21, cos(psi / 2));
}

static PyObject *stamp_error(PyObject *t) {
    PyErr_Format(PyExc_ValueError, "a Foxglove message's time must be a float >= 0 s, got %R", t);
    return NULL;
}

/* pose_in_frame(t, x, y, psi): foxglove.PoseInFrame in "world" */
static PyObject *pose_in_frame(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    (void)mod;
    double x, y, psi;
    if (pose_args(args, nargs, &x, &y, &psi) < 0) return NULL;
    unsigned char out[160], *p = out;
    Py_ssize_t n = put_stamp(p, args[0]);
    if (n < 0) return stamp_error(args[0]);
    p += n;
    memcpy(p, WORLD_FRAME, sizeof WORLD_FRAME); p += sizeof WORLD_FRAME;
    memcpy(p, POSE_HEAD, sizeof POSE_HEAD); p += sizeof POSE_HEAD;
    p = put_vec(p, x, y);
    *p++ = 0x12; *p++ = 36;
    p = put_quat(p, psi);
    return PyBytes_FromStringAndSize((const char *)out, p - out);
}

/* frame_transform(t, x, y, psi): foxglove.FrameTransform world -> base_link */
static PyObject *frame_transform(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    (void)mod;
    double x, y, psi;
    if (pose_args(args, nargs, &x, &y, &psi) < 0) return NULL;
    unsigned char out[160], *p = out;
    Py_ssize_t n = put_stamp(p, args[0]);
    if (n < 0) return stamp_error(args[0]);
    p += n;
    memcpy(p, TF_FRAMES, sizeof TF_FRAMES); p += sizeof TF_FRAMES;
    *p++ = 0x22; *p++ = 27;
    p = put_vec(p, x, y);
    *p++ = 0x2A; *p++ = 36;
    p = put_quat(p, psi);
    return PyBytes_FromStringAndSize((const char *)out, p - out);
}

/* path_points(path): a line's points (foxglove.LinePrimitive field 5, each a foxglove.Point3 of
 * (x, y, 0)) as foxglove-sdk encodes them: a coordinate equal to 0.0 (-0.0 too) left out, as proto3
 * leaves a default; None if an item is not a pair of floats (the caller then uses foxglove-sdk).
 * The bytes of logs.scene._Packer.path_points (its Python twin). */
static PyObject *path_points(PyObject *mod, PyObject *path) {
    (void)mod;
    PyObject *seq = PySequence_Fast(path, "path_points: a sequence of (x, y)");
    if (!seq) return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    PyObject *out = PyBytes_FromStringAndSize(NULL, n * 20);
    if (!out) { Py_DECREF(seq); return NULL; }
    unsigned char *p = (unsigned char *)PyBytes_AS_STRING(out), *start = p;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *pt = PySequence_Fast_GET_ITEM(seq, i);
        if (!PyTuple_CheckExact(pt) || PyTuple_GET_SIZE(pt) != 2 || !PyFloat_CheckExact(PyTuple_GET_ITEM(pt, 0))
            || !PyFloat_CheckExact(PyTuple_GET_ITEM(pt, 1))) {
            Py_DECREF(out);
            Py_DECREF(seq);
            Py_RETURN_NONE;
        }
        double x = PyFloat_AS_DOUBLE(PyTuple_GET_ITEM(pt, 0)), y = PyFloat_AS_DOUBLE(PyTuple_GET_ITEM(pt, 1));
        unsigned char *len = p + 1;
        *p = 0x2A;
        p += 2;
        if (x != 0.0) p = put_double_field(p, 0x09, x);
        if (y != 0.0) p = put_double_field(p, 0x11, y);
        *len = (unsigned char)(p - len - 1);
    }
    Py_DECREF(seq);
    if (_PyBytes_Resize(&out, p - start) < 0) return NULL;
    return out;
}

static PyMethodDef module_methods[] = {
    {"path_points", (PyCFunction)path_points, METH_O,
     "path_points(path) -> bytes | None: the points of a line strip, as foxglove-sdk encodes them"},
    {"pose_in_frame", (PyCFunction)(void (*)(void))pose_in_frame, METH_FASTCALL,
     "pose_in_frame(t, x, y, psi): foxglove.PoseInFrame bytes (logs.scene._Packer's)"},
    {"frame_transform", (PyCFunction)(void (*)(void))frame_transform, METH_FASTCALL,
     "frame_transform(t, x, y, psi): foxglove.FrameTransform bytes (logs.scene._Packer's)"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_row_native",
    .m_doc = "The Recorder's per-message hot path (see logs/row_native.c).",
    .m_size = -1,
    .m_methods = module_methods,
};

PyMODINIT_FUNC PyInit__row_native(void) {
    if (PyType_Ready(&StateType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    Py_INCREF(&StateType);
    if (PyModule_AddObject(m, "ChannelState", (PyObject *)&StateType) < 0) {
        Py_DECREF(&StateType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
