/* The reader's hot paths (logs/reader.py, loaded by logs/read_native.py): a decompressed MCAP
 * chunk's records scanned, and one channel's flat protobuf rows (logs/protorow.py's layout)
 * decoded straight into column buffers, with no Python object per record.
 *
 * Both functions accept only what the pure-Python path reads the same way and say so otherwise:
 * index_chunk returns None for a chunk that is not plain Message records (schemas, channels,
 * a torn record: the Python path parses it with mcap and raises mcap's errors), decode_rows
 * returns None for a chunk with a torn record (other records than messages are skipped), and it
 * hands back the data of every row it does not take as exactly the full layout (a field left out,
 * a NaN, invalid UTF-8, another encoder's order...), which the caller decodes with
 * RowCodec.decode, as the Python path does every row.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "MCAP and protobuf fixed-width values are little-endian; this decoder copies them as the host's"
#endif

#define OP_MESSAGE 0x05
#define PREFIX 9       /* opcode (1) + record length (8) */
#define MSG_HEAD 22    /* channel id (2), sequence (4), log time (8), publish time (8) */

enum { K_FLOAT = 0, K_INT = 1, K_BOOL = 2, K_STR = 3 };

static uint64_t rd64(const unsigned char *p) { uint64_t v; memcpy(&v, p, 8); return v; } /* little-endian host */
static uint16_t rd16(const unsigned char *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

/* One channel's log times, growing. */
typedef struct { unsigned cid; int64_t *t; Py_ssize_t n, cap; } Times;

/* index_chunk(data) -> {channel id: bytes of int64 log times, in order} or None (not only complete
 * Message records, or a log time beyond int64). */
static PyObject *index_chunk(PyObject *self, PyObject *arg) {
    (void)self;
    Py_buffer view;
    if (PyObject_GetBuffer(arg, &view, PyBUF_SIMPLE) < 0) return NULL;
    const unsigned char *buf = view.buf;
    Py_ssize_t size = view.len, pos = 0;
    Times *chans = NULL;
    Py_ssize_t nchan = 0, capchan = 0, last = -1;
    PyObject *out = NULL;
    int regular = 1;
    while (pos < size) {
        if (size - pos < PREFIX) { regular = 0; break; }
        uint64_t len = rd64(buf + pos + 1);
        if (buf[pos] != OP_MESSAGE || len < MSG_HEAD || len > (uint64_t)(size - pos - PREFIX)) { regular = 0; break; }
        const unsigned char *body = buf + pos + PREFIX;
        unsigned cid = rd16(body);
        uint64_t log = rd64(body + 6);
        if (log > (uint64_t)INT64_MAX) { regular = 0; break; }
        if (last < 0 || chans[last].cid != cid) {
            last = -1;
            for (Py_ssize_t i = 0; i < nchan; i++) if (chans[i].cid == cid) { last = i; break; }
            if (last < 0) {
                if (nchan == capchan) {
                    Py_ssize_t cap = capchan ? 2 * capchan : 16;
                    Times *grown = PyMem_Realloc(chans, cap * sizeof(Times));
                    if (!grown) { PyErr_NoMemory(); goto done; }
                    chans = grown, capchan = cap;
                }
                chans[nchan] = (Times){cid, NULL, 0, 0};
                last = nchan++;
            }
        }
        Times *c = &chans[last];
        if (c->n == c->cap) {
            Py_ssize_t cap = c->cap ? 2 * c->cap : 256;
            int64_t *grown = PyMem_Realloc(c->t, cap * sizeof(int64_t));
            if (!grown) { PyErr_NoMemory(); goto done; }
            c->t = grown, c->cap = cap;
        }
        c->t[c->n++] = (int64_t)log;
        pos += PREFIX + (Py_ssize_t)len;
    }
    if (!regular) { out = Py_NewRef(Py_None); goto done; }
    out = PyDict_New();
    if (!out) goto done;
    for (Py_ssize_t i = 0; i < nchan; i++) {
        PyObject *key = PyLong_FromUnsignedLong(chans[i].cid);
        PyObject *val = PyBytes_FromStringAndSize((const char *)chans[i].t, chans[i].n * (Py_ssize_t)sizeof(int64_t));
        int bad = !key || !val || PyDict_SetItem(out, key, val) < 0;
        Py_XDECREF(key);
        Py_XDECREF(val);
        if (bad) { Py_CLEAR(out); goto done; }
    }
done:
    for (Py_ssize_t i = 0; i < nchan; i++) PyMem_Free(chans[i].t);
    PyMem_Free(chans);
    PyBuffer_Release(&view);
    return out;
}

/* A field of the layout, in wire order (logs/protorow.py RowCodec._layout: the fixed-size fields
 * in field-number order, then the strings). slot: its output column, -1 if not asked for. */
typedef struct {
    int kind;
    const unsigned char *tag;
    Py_ssize_t tag_len;
    Py_ssize_t slot;
    /* output */
    char *fixed;        /* n rows of 8 bytes (float, int) or 1 byte (bool) */
    PyObject *strings;  /* list of str */
    PyObject *cache[8]; /* the last distinct strings seen (borrowed from interned) */
    int ncache;
} Field;

static int ascii_only(const unsigned char *s, Py_ssize_t n) {
    for (Py_ssize_t i = 0; i < n; i++) if (s[i] & 0x80) return 0;
    return 1;
}

/* The str of a wanted string field's bytes, one object per distinct value (interned); NULL with
 * no error set: not valid UTF-8 (the row is then the caller's). */
static PyObject *string_of(Field *f, PyObject *interned, const unsigned char *s, Py_ssize_t n) {
    for (int i = 0; i < f->ncache; i++) {
        Py_ssize_t len;
        const char *u = PyUnicode_AsUTF8AndSize(f->cache[i], &len);
        if (u && len == n && memcmp(u, s, n) == 0) return Py_NewRef(f->cache[i]);
    }
    PyObject *str = PyUnicode_DecodeUTF8((const char *)s, n, "strict");
    if (!str) {
        if (PyErr_ExceptionMatches(PyExc_UnicodeDecodeError)) PyErr_Clear();
        return NULL;
    }
    PyObject *one = PyDict_SetDefault(interned, str, str); /* borrowed */
    Py_DECREF(str);
    if (!one) return NULL;
    if (f->ncache < 8) f->cache[f->ncache++] = one;
    else f->cache[7] = one;
    return Py_NewRef(one);
}

/* The row's values into the fields' buffers at row r: 1 if it is exactly the full layout with
 * every double finite (what RowCodec._decode_layout returns unchanged), 0 if not (nothing kept),
 * -1 on an error. */
static int decode_one(Field *fields, Py_ssize_t nf, Py_ssize_t r, const unsigned char *d, Py_ssize_t len,
                      PyObject *interned, PyObject **strs) {
    Py_ssize_t pos = 0, nstr = 0;
    for (Py_ssize_t i = 0; i < nf; i++) {
        Field *f = &fields[i];
        if (len - pos < f->tag_len || memcmp(d + pos, f->tag, f->tag_len) != 0) goto reject;
        pos += f->tag_len;
        if (f->kind == K_BOOL) {
            if (len - pos < 1) goto reject;
            if (f->slot >= 0) f->fixed[r] = d[pos] != 0;
            pos += 1;
        } else if (f->kind != K_STR) {
            if (len - pos < 8) goto reject;
            if (f->kind == K_FLOAT) {
                double v;
                memcpy(&v, d + pos, 8);
                if (!isfinite(v)) goto reject; /* the runtime path makes it None */
            }
            if (f->slot >= 0) memcpy(f->fixed + 8 * r, d + pos, 8);
            pos += 8;
        } else {
            uint64_t n = 0;
            int shift = 0;
            for (;;) {
                if (pos >= len || shift > 56) goto reject;
                unsigned char b = d[pos++];
                n |= (uint64_t)(b & 0x7F) << shift;
                shift += 7;
                if (!(b & 0x80)) break;
            }
            if (n > (uint64_t)(len - pos)) goto reject;
            const unsigned char *s = d + pos;
            if (f->slot >= 0) {
                PyObject *str = string_of(f, interned, s, (Py_ssize_t)n);
                if (!str) {
                    if (PyErr_Occurred()) goto fail;
                    goto reject;
                }
                strs[nstr++] = str;
            } else if (!ascii_only(s, (Py_ssize_t)n)) {
                PyObject *str = PyUnicode_DecodeUTF8((const char *)s, (Py_ssize_t)n, "strict");
                if (!str) {
                    if (!PyErr_ExceptionMatches(PyExc_UnicodeDecodeError)) goto fail;
                    PyErr_Clear();
                    goto reject;
                }
                Py_DECREF(str);
            }
            pos += (Py_ssize_t)n;
        }
    }
    if (pos != len) goto reject;
    nstr = 0;
    for (Py_ssize_t i = 0; i < nf; i++) {
        Field *f = &fields[i];
        if (f->kind == K_STR && f->slot >= 0) {
            if (PyList_Append(f->strings, strs[nstr]) < 0) goto fail;
            Py_DECREF(strs[nstr]);
            strs[nstr++] = NULL;
        }
    }
    return 1;
reject:
    for (Py_ssize_t i = 0; i < nstr; i++) Py_CLEAR(strs[i]);
    return 0;
fail:
    for (Py_ssize_t i = 0; i < nstr; i++) Py_CLEAR(strs[i]);
    return -1;
}

/* decode_rows(data, channel_id, fields, columns, start, interned) -> (rows, others) or None (a
 * chunk with a torn record, or trailing bytes).
 * fields: ((kind, tag bytes, slot), ...) in wire order; columns: the topic's output columns by
 * slot, a writable buffer of 8-byte (float, int) or 1-byte (bool) items for a fixed field, a list
 * for a string (appended to); the chunk's rows go to rows start, start + 1, ...; others:
 * ((row, data), ...) of the rows not decoded here (row counted from start), whose places hold 0
 * (None in a string list). */
static PyObject *decode_rows(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 6 || !PyLong_Check(args[1]) || !PyTuple_Check(args[2]) || !PyList_Check(args[3]) ||
        !PyDict_Check(args[5])) {
        PyErr_SetString(PyExc_TypeError,
                        "decode_rows(data, channel_id, fields: tuple, columns: list, start, interned: dict)");
        return NULL;
    }
    long cid = PyLong_AsLong(args[1]);
    Py_ssize_t start = PyLong_AsSsize_t(args[4]);
    if ((cid == -1 || start == -1) && PyErr_Occurred()) return NULL;
    if (start < 0) {
        PyErr_SetString(PyExc_ValueError, "start must be >= 0");
        return NULL;
    }
    PyObject *spec = args[2], *outputs = args[3], *interned = args[5];
    Py_ssize_t nf = PyTuple_GET_SIZE(spec), nslots = PyList_GET_SIZE(outputs);
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_SIMPLE) < 0) return NULL;
    const unsigned char *buf = view.buf;
    Py_ssize_t size = view.len;
    PyObject *result = NULL, *others = NULL;
    Field *fields = PyMem_Calloc(nf ? nf : 1, sizeof(Field));
    Py_buffer *outs = PyMem_Calloc(nf ? nf : 1, sizeof(Py_buffer));
    char *held = PyMem_Calloc(nf ? nf : 1, 1); /* which outs are held */
    PyObject **strs = PyMem_Calloc(nf ? nf : 1, sizeof(PyObject *));
    if (!fields || !outs || !held || !strs) { PyErr_NoMemory(); goto done; }
    for (Py_ssize_t i = 0; i < nf; i++) {
        PyObject *item = PyTuple_GET_ITEM(spec, i);
        char *tag;
        if (!PyTuple_Check(item) || PyTuple_GET_SIZE(item) != 3 ||
            PyBytes_AsStringAndSize(PyTuple_GET_ITEM(item, 1), &tag, &fields[i].tag_len) < 0) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_TypeError, "a field is (kind, tag, slot)");
            goto done;
        }
        fields[i].kind = (int)PyLong_AsLong(PyTuple_GET_ITEM(item, 0));
        fields[i].slot = PyLong_AsSsize_t(PyTuple_GET_ITEM(item, 2));
        fields[i].tag = (const unsigned char *)tag;
        if (PyErr_Occurred()) goto done;
        if (fields[i].kind < K_FLOAT || fields[i].kind > K_STR || fields[i].slot >= nslots) {
            PyErr_SetString(PyExc_ValueError, "a field's kind or slot is out of range");
            goto done;
        }
    }
    /* count the channel's messages first: the columns must hold them */
    Py_ssize_t rows = 0, pos = 0;
    while (pos < size) {
        uint64_t len;
        if (size - pos < PREFIX || (len = rd64(buf + pos + 1)) > (uint64_t)(size - pos - PREFIX) ||
            (buf[pos] == OP_MESSAGE && len < MSG_HEAD)) {
            result = Py_NewRef(Py_None);
            goto done;
        }
        rows += buf[pos] == OP_MESSAGE && rd16(buf + pos + PREFIX) == cid;
        pos += PREFIX + (Py_ssize_t)len;
    }
    for (Py_ssize_t i = 0; i < nf; i++) {
        Field *f = &fields[i];
        if (f->slot < 0) continue;
        PyObject *col = PyList_GET_ITEM(outputs, f->slot);
        if (f->kind == K_STR) {
            if (!PyList_Check(col)) {
                PyErr_SetString(PyExc_TypeError, "a string field's column is a list");
                goto done;
            }
            f->strings = col;
            continue;
        }
        if (PyObject_GetBuffer(col, &outs[i], PyBUF_WRITABLE) < 0) goto done;
        held[i] = 1;
        Py_ssize_t width = f->kind == K_BOOL ? 1 : 8;
        if (outs[i].len < (start + rows) * width) {
            PyErr_SetString(PyExc_ValueError, "a column is shorter than its rows");
            goto done;
        }
        f->fixed = (char *)outs[i].buf + start * width;
    }
    others = PyList_New(0);
    if (!others) goto done;
    Py_ssize_t r = 0;
    for (pos = 0; pos < size;) {
        uint64_t len = rd64(buf + pos + 1);
        const unsigned char *body = buf + pos + PREFIX;
        int message = buf[pos] == OP_MESSAGE;
        pos += PREFIX + (Py_ssize_t)len;
        if (!message || rd16(body) != cid) continue;
        const unsigned char *data = body + MSG_HEAD;
        Py_ssize_t dlen = (Py_ssize_t)len - MSG_HEAD;
        int got = decode_one(fields, nf, r, data, dlen, interned, strs);
        if (got < 0) goto done;
        if (!got) {
            for (Py_ssize_t i = 0; i < nf; i++) {
                Field *f = &fields[i];
                if (f->slot < 0) continue;
                if (f->kind == K_STR) {
                    if (PyList_Append(f->strings, Py_None) < 0) goto done;
                } else {
                    memset(f->fixed + (f->kind == K_BOOL ? 1 : 8) * r, 0, f->kind == K_BOOL ? 1 : 8);
                }
            }
            PyObject *item = Py_BuildValue("(ny#)", start + r, (const char *)data, dlen);
            if (!item || PyList_Append(others, item) < 0) { Py_XDECREF(item); goto done; }
            Py_DECREF(item);
        }
        r++;
    }
    result = Py_BuildValue("(nO)", rows, others);
done:
    Py_XDECREF(others);
    if (outs && held)
        for (Py_ssize_t i = 0; i < nf; i++) if (held[i]) PyBuffer_Release(&outs[i]);
    PyMem_Free(fields);
    PyMem_Free(outs);
    PyMem_Free(held);
    PyMem_Free(strs);
    PyBuffer_Release(&view);
    return result;
}

static PyMethodDef methods[] = {
    {"index_chunk", index_chunk, METH_O,
     "index_chunk(data) -> {channel id: int64 log times as bytes} of a chunk of Message records, or None"},
    {"decode_rows", (PyCFunction)(void (*)(void))decode_rows, METH_FASTCALL,
     "decode_rows(data, channel_id, fields, columns, start, interned) -> (rows, others) or None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_read_native",
    "A recorded run's chunks scanned and its flat protobuf rows decoded into columns (logs/read_native.py).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__read_native(void) { return PyModule_Create(&module); }
