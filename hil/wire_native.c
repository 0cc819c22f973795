/* hil._wire_native: the per-step wire codecs in C (see hil/wire_native.py).
 *
 * FrameLayout: one DBC message's encode/decode, with the layout given by Python at load
 * time (hil/frames.py derives it from the DBC, as for its generated codec), so the DBC
 * stays the one source. The arithmetic is the generated codec's (and so cantools'):
 *   encode: v = min(max(v, lo), hi); raw = round((v - offset) / scale) (round half even:
 *           nearbyint in the default rounding mode on the same double); bits = raw & mask
 *   decode: r = bits (sign-extended if signed); value = r * scale + offset (an int for an
 *           identity conversion)
 * Python refuses (and keeps its own codec for) a layout where these doubles are not exact:
 * a range beyond +-2^53, raw values beyond +-2^62, a frame of more than 8 bytes.
 *
 * MessageWire: MAVLink 2 framing of one message type from its struct format (pymavlink's
 * wire order): payload packed little endian, trailing zeros cut (one kept), X.25 CRC
 * with crc_extra. Errors are struct's (struct.error, OverflowError for a float32 overflow).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <errno.h>
#include <sys/socket.h>
#include <netinet/in.h>
#include <arpa/inet.h>

static uint8_t crc8_table[256];
static PyObject *struct_error; /* struct.error */

static void crc8_init(void)
{
    for (int b = 0; b < 256; b++) {
        unsigned c = (unsigned)b;
        for (int i = 0; i < 8; i++)
            c = (c & 0x80) ? ((c << 1) ^ 0x1D) & 0xFF : (c << 1) & 0xFF;
        crc8_table[b] = (uint8_t)c;
    }
}

/* CRC-8/SAE-J1850 state after the frame id (2 bytes little endian), before the data */
static unsigned crc8_of_id(unsigned frame_id)
{
    unsigned c = 0xFF;
    c = crc8_table[c ^ (frame_id & 0xFF)];
    c = crc8_table[c ^ ((frame_id >> 8) & 0xFF)];
    return c;
}

static unsigned crc8_data(unsigned c, const uint8_t *d, Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++)
        c = crc8_table[c ^ d[i]];
    return c ^ 0xFF;
}

static PyObject *py_crc8(PyObject *self, PyObject *args)
{
    unsigned frame_id;
    Py_buffer b;
    (void)self;
    if (!PyArg_ParseTuple(args, "Iy*", &frame_id, &b))
        return NULL;
    unsigned c = crc8_data(crc8_of_id(frame_id), b.buf, b.len < 7 ? b.len : 7);
    PyBuffer_Release(&b);
    return PyLong_FromUnsignedLong(c);
}

/* ------------------------------------------------------------------ FrameLayout */

#define TWO53 9007199254740992.0

typedef struct {
    PyObject *name; /* interned str */
    int shift, length, is_signed, is_crc;
    int linear; /* 0: identity; 1: raw * scale + offset, a float; 2: the same with int scale and offset, an int */
    double scale, offset, lo, hi;
    uint64_t mask;
} Signal;

typedef struct {
    PyObject_HEAD
    unsigned frame_id;
    int nbytes, big, with_crc, nsig, nargs;
    unsigned crc_init;
    Signal *sig;
} FrameLayout;

static void layout_dealloc(FrameLayout *self)
{
    if (self->sig) {
        for (int i = 0; i < self->nsig; i++)
            Py_XDECREF(self->sig[i].name);
        PyMem_Free(self->sig);
    }
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* FrameLayout(frame_id, nbytes, big_endian, with_crc, signals): signals a sequence of
 * (name, shift, length, signed, linear, scale, offset, lo, hi, is_crc) in DBC order */
static int layout_init(FrameLayout *self, PyObject *args, PyObject *kw)
{
    unsigned frame_id;
    int nbytes, big, with_crc;
    PyObject *sigs;
    (void)kw;
    if (!PyArg_ParseTuple(args, "IippO", &frame_id, &nbytes, &big, &with_crc, &sigs))
        return -1;
    if (nbytes < 1 || nbytes > 8 || (with_crc && nbytes != 8)) {
        PyErr_Format(PyExc_ValueError, "FrameLayout: %d bytes (1..8; 8 with a CRC)", nbytes);
        return -1;
    }
    PyObject *seq = PySequence_Fast(sigs, "FrameLayout: signals must be a sequence");
    if (!seq)
        return -1;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    self->sig = PyMem_Calloc(n ? (size_t)n : 1, sizeof(Signal));
    if (!self->sig) {
        Py_DECREF(seq);
        PyErr_NoMemory();
        return -1;
    }
    self->nsig = 0;
    self->nargs = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        Signal *s = &self->sig[i];
        PyObject *name;
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(seq, i), "Uiipidddd" "p;FrameLayout: a signal is "
                              "(name, shift, length, signed, linear, scale, offset, lo, hi, is_crc)",
                              &name, &s->shift, &s->length, &s->is_signed, &s->linear, &s->scale, &s->offset,
                              &s->lo, &s->hi, &s->is_crc)) {
            Py_DECREF(seq);
            return -1;
        }
        Py_INCREF(name);
        PyUnicode_InternInPlace(&name);
        s->name = name;
        self->nsig++;
        if (s->length < 1 || s->length > 52 || s->shift < 0 || s->shift + s->length > nbytes * 8
            || !(fabs(s->lo) <= TWO53) || !(fabs(s->hi) <= TWO53)) {
            PyErr_Format(PyExc_ValueError, "FrameLayout: signal %U: layout or range not exact in doubles", name);
            Py_DECREF(seq);
            return -1;
        }
        if (s->linear) {  /* the raw values of the range must be exact int64s */
            double a = (s->lo - s->offset) / s->scale, b = (s->hi - s->offset) / s->scale;
            /* integer conversion: value - offset exact in doubles, any raw value's int in int64 */
            int int_ok = s->linear != 2 || (fabs(s->lo - s->offset) <= TWO53 && fabs(s->hi - s->offset) <= TWO53
                                            && fabs(s->scale) * TWO53 + fabs(s->offset) < 4.6e18);
            double z = (0.0 - s->offset) / s->scale;  /* the raw value of 0, not given */
            if (s->linear < 0 || s->linear > 2 || !(fabs(a) < 4.6e18) || !(fabs(b) < 4.6e18) || !(fabs(z) < 4.6e18)
                || !int_ok) {
                PyErr_Format(PyExc_ValueError, "FrameLayout: signal %U: raw range beyond int64", name);
                Py_DECREF(seq);
                return -1;
            }
        }
        s->mask = ((uint64_t)1 << s->length) - 1;
        if (!s->is_crc)
            self->nargs++;
    }
    Py_DECREF(seq);
    self->frame_id = frame_id;
    self->nbytes = nbytes;
    self->big = big;
    self->with_crc = with_crc;
    self->crc_init = crc8_of_id(frame_id);
    return 0;
}

/* The raw integer of one value (None: a signal not given, the value 0 unclipped, as the
 * generated codec's default for a signal whose range leaves 0 out); -1 with an exception set */
static int raw_of(const Signal *s, PyObject *v, int64_t *out)
{
    double x;
    if (v == Py_None) {
        x = 0.0;
        goto convert;
    }
    if (PyFloat_Check(v)) {
        x = PyFloat_AS_DOUBLE(v);
    } else if (PyLong_Check(v)) {
        int ovf;
        long long iv = PyLong_AsLongLongAndOverflow(v, &ovf);
        if (iv == -1 && PyErr_Occurred())
            return -1;
        if (ovf || iv > (long long)TWO53 || iv < -(long long)TWO53) {
            /* beyond +-2^53, so beyond the range (|lo|, |hi| <= 2^53): saturates */
            x = (ovf ? ovf < 0 : iv < 0) ? s->lo : s->hi;
            if (x < s->lo) x = s->lo;
            if (s->hi < x) x = s->hi;
            goto convert;
        }
        x = (double)iv;  /* exact */
        if (!s->linear) {  /* Python compares the int exactly; so does this (|iv| <= 2^53) */
            if (s->lo > x) x = s->lo;
            if (s->hi < x) x = s->hi;
            *out = (int64_t)x;
            return 0;
        }
    } else {
        PyErr_Format(PyExc_TypeError, "%U: a float or int, not %.100s", s->name, Py_TYPE(v)->tp_name);
        return -1;
    }
    /* min(max(v, lo), hi) as Python: NaN passes through both */
    if (s->lo > x) x = s->lo;
    if (s->hi < x) x = s->hi;
convert:
    if (s->linear)
        x = (x - s->offset) / s->scale;
    if (isnan(x)) {
        PyErr_SetString(PyExc_ValueError, "cannot convert float NaN to integer");
        return -1;
    }
    *out = (int64_t)nearbyint(x);
    return 0;
}

static void pack_bytes(const FrameLayout *self, uint64_t raw, uint8_t *d)
{
    int n = self->nbytes;
    for (int i = 0; i < n; i++)
        d[self->big ? n - 1 - i : i] = (uint8_t)(raw >> (8 * i));
    if (self->with_crc)
        d[7] = (uint8_t)crc8_data(self->crc_init, d, 7);
}

/* encode(*values): values of the signals but the CRC, in DBC order -> bytes */
static PyObject *layout_encode(FrameLayout *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != self->nargs) {
        PyErr_Format(PyExc_TypeError, "encode takes %d values (one per signal but the CRC), got %zd",
                     self->nargs, nargs);
        return NULL;
    }
    uint64_t raw = 0;
    Py_ssize_t a = 0;
    for (int i = 0; i < self->nsig; i++) {
        const Signal *s = &self->sig[i];
        if (s->is_crc)
            continue;
        int64_t r;
        if (raw_of(s, args[a++], &r) < 0)
            return NULL;
        raw |= ((uint64_t)r & s->mask) << s->shift;
    }
    uint8_t d[8];
    pack_bytes(self, raw, d);
    return PyBytes_FromStringAndSize((const char *)d, self->nbytes);
}

static int layout_raw(FrameLayout *self, PyObject *data, uint64_t *raw, int *crc_ok)
{
    Py_buffer b;
    if (PyObject_GetBuffer(data, &b, PyBUF_SIMPLE) < 0)
        return -1;
    if (b.len != self->nbytes) {
        PyErr_Format(PyExc_ValueError, "decode: %zd bytes, the frame has %d", b.len, self->nbytes);
        PyBuffer_Release(&b);
        return -1;
    }
    const uint8_t *d = b.buf;
    uint64_t r = 0;
    for (int i = 0; i < self->nbytes; i++)
        r |= (uint64_t)d[self->big ? self->nbytes - 1 - i : i] << (8 * i);
    *crc_ok = self->with_crc ? crc8_data(self->crc_init, d, 7) == d[7] : 1;
    PyBuffer_Release(&b);
    *raw = r;
    return 0;
}

static PyObject *value_of(const Signal *s, uint64_t raw)
{
    int64_t r = (int64_t)((raw >> s->shift) & s->mask);
    if (s->is_crc)  /* the CRC byte as it is, as the generated decode gives it */
        return PyLong_FromLongLong(r);
    if (s->is_signed) {
        int64_t sign = (int64_t)1 << (s->length - 1);
        r = (r ^ sign) - sign;
    }
    if (s->linear == 2)  /* cantools' LinearIntegerConversion: ints stay ints */
        return PyLong_FromLongLong(r * (int64_t)s->scale + (int64_t)s->offset);
    if (s->linear)
        return PyFloat_FromDouble((double)r * s->scale + s->offset);
    return PyLong_FromLongLong(r);
}

/* decode(data) -> ({signal: value}, crc_ok) as the generated codec's decode */
static PyObject *layout_decode(FrameLayout *self, PyObject *data)
{
    uint64_t raw;
    int crc_ok;
    if (layout_raw(self, data, &raw, &crc_ok) < 0)
        return NULL;
    PyObject *out = PyDict_New();
    if (!out)
        return NULL;
    for (int i = 0; i < self->nsig; i++) {
        PyObject *v = value_of(&self->sig[i], raw);
        if (!v || PyDict_SetItem(out, self->sig[i].name, v) < 0) {
            Py_XDECREF(v);
            Py_DECREF(out);
            return NULL;
        }
        Py_DECREF(v);
    }
    return Py_BuildValue("(NO)", out, crc_ok ? Py_True : Py_False);
}

/* decode_values(data) -> ((values in DBC order), crc_ok) */
static PyObject *layout_decode_values(FrameLayout *self, PyObject *data)
{
    uint64_t raw;
    int crc_ok;
    if (layout_raw(self, data, &raw, &crc_ok) < 0)
        return NULL;
    PyObject *out = PyTuple_New(self->nsig);
    if (!out)
        return NULL;
    for (int i = 0; i < self->nsig; i++) {
        PyObject *v = value_of(&self->sig[i], raw);
        if (!v) {
            Py_DECREF(out);
            return NULL;
        }
        PyTuple_SET_ITEM(out, i, v);
    }
    return Py_BuildValue("(NO)", out, crc_ok ? Py_True : Py_False);
}

static PyObject *layout_names(FrameLayout *self, void *closure)
{
    (void)closure;
    PyObject *t = PyTuple_New(self->nsig);
    if (!t)
        return NULL;
    for (int i = 0; i < self->nsig; i++) {
        Py_INCREF(self->sig[i].name);
        PyTuple_SET_ITEM(t, i, self->sig[i].name);
    }
    return t;
}

static PyMethodDef layout_methods[] = {
    {"encode", (PyCFunction)(void (*)(void))layout_encode, METH_FASTCALL,
     "encode(*values) -> bytes: the signals but the CRC, in DBC order (None: not given, 0 unclipped)"},
    {"decode", (PyCFunction)layout_decode, METH_O, "decode(data) -> ({signal: value}, crc_ok)"},
    {"decode_values", (PyCFunction)layout_decode_values, METH_O,
     "decode_values(data) -> ((values in DBC order), crc_ok)"},
    {NULL, NULL, 0, NULL}
};

static PyGetSetDef layout_getset[] = {
    {"names", (getter)layout_names, NULL, "the signal names in DBC order", NULL},
    {NULL, NULL, NULL, NULL, NULL}
};

static PyTypeObject FrameLayoutType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hil._wire_native.FrameLayout",
    .tp_basicsize = sizeof(FrameLayout),
    .tp_dealloc = (destructor)layout_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "FrameLayout(frame_id, nbytes, big_endian, with_crc, signals): one DBC message's codec",
    .tp_methods = layout_methods,
    .tp_getset = layout_getset,
    .tp_init = (initproc)layout_init,
    .tp_new = PyType_GenericNew,
};

/* ------------------------------------------------------------------ MessageWire */

#define MAV_MAX_PAYLOAD 255
#define MAV_MAX_FIELDS 512

typedef struct {
    PyObject_HEAD
    uint32_t msg_id;
    uint8_t crc_extra;
    int size, nvalues;
    char *types; /* one struct code per value, wire order */
    int is_odometry; /* the struct format of ODOMETRY (id 331): pose_pack/pose_unpack take it */
} MessageWire;

#define ODOMETRY_FORMAT "<Qfff4fffffff21f21fBBBBb"

static void wire_dealloc(MessageWire *self)
{
    PyMem_Free(self->types);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int code_size(char c)
{
    switch (c) {
    case 'B': case 'b': return 1;
    case 'H': case 'h': return 2;
    case 'I': case 'i': case 'f': return 4;
    case 'Q': case 'q': case 'd': return 8;
    default: return 0;
    }
}

/* MessageWire(msg_id, crc_extra, struct_format): format '<' then [count]code, code in BbHhIiQqfd */
static int wire_init(MessageWire *self, PyObject *args, PyObject *kw)
{
    unsigned msg_id, crc_extra;
    const char *fmt;
    (void)kw;
    if (!PyArg_ParseTuple(args, "IIs", &msg_id, &crc_extra, &fmt))
        return -1;
    if (msg_id > 0xFFFFFF || crc_extra > 255 || fmt[0] != '<') {
        PyErr_Format(PyExc_ValueError, "MessageWire: id %u, crc_extra %u, format %s", msg_id, crc_extra, fmt);
        return -1;
    }
    char codes[MAV_MAX_FIELDS];
    int nv = 0, size = 0;
    for (const char *p = fmt + 1; *p;) {
        long count = 1;
        if (*p >= '0' && *p <= '9') {
            count = 0;
            while (*p >= '0' && *p <= '9' && count < 100000)
                count = count * 10 + (*p++ - '0');
        }
        int cs = code_size(*p);
        if (!cs || nv + count > MAV_MAX_FIELDS) {
            PyErr_Format(PyExc_ValueError, "MessageWire: format %s: only counts and BbHhIiQqfd are framed", fmt);
            return -1;
        }
        for (long i = 0; i < count; i++)
            codes[nv++] = *p;
        size += cs * (int)count;
        p++;
    }
    if (size < 1 || size > MAV_MAX_PAYLOAD) {
        PyErr_Format(PyExc_ValueError, "MessageWire: payload of %d bytes", size);
        return -1;
    }
    PyMem_Free(self->types);
    self->types = PyMem_Malloc((size_t)nv);
    if (!self->types) {
        PyErr_NoMemory();
        return -1;
    }
    memcpy(self->types, codes, (size_t)nv);
    self->msg_id = msg_id;
    self->crc_extra = (uint8_t)crc_extra;
    self->size = size;
    self->nvalues = nv;
    self->is_odometry = msg_id == 331 && strcmp(fmt, ODOMETRY_FORMAT) == 0;
    return 0;
}

static inline uint16_t x25_byte(uint16_t crc, uint8_t b)
{
    uint8_t tmp = b ^ (uint8_t)(crc & 0xFF);
    tmp ^= (uint8_t)(tmp << 4);
    return (uint16_t)((crc >> 8) ^ ((uint16_t)tmp << 8) ^ ((uint16_t)tmp << 3) ^ (tmp >> 4));
}

static uint16_t x25(const uint8_t *d, Py_ssize_t n, uint8_t extra)
{
    uint16_t crc = 0xFFFF;
    for (Py_ssize_t i = 0; i < n; i++)
        crc = x25_byte(crc, d[i]);
    return x25_byte(crc, extra);
}

static void put_le(uint8_t *d, uint64_t v, int n)
{
    for (int i = 0; i < n; i++)
        d[i] = (uint8_t)(v >> (8 * i));
}

static uint64_t get_le(const uint8_t *d, int n)
{
    uint64_t v = 0;
    for (int i = 0; i < n; i++)
        v |= (uint64_t)d[i] << (8 * i);
    return v;
}

/* An integer for struct code c into *out, struct's errors otherwise */
static int pack_int(char c, PyObject *v, uint64_t *out)
{
    if (!PyLong_Check(v)) {
        PyObject *idx = PyNumber_Check(v) && Py_TYPE(v)->tp_as_number->nb_index ? PyNumber_Index(v) : NULL;
        if (!idx) {
            PyErr_Clear();
            PyErr_SetString(struct_error, "required argument is not an integer");
            return -1;
        }
        int r = pack_int(c, idx, out);
        Py_DECREF(idx);
        return r;
    }
    if (c == 'Q') {
        unsigned long long u = PyLong_AsUnsignedLongLong(v);
        if (u == (unsigned long long)-1 && PyErr_Occurred()) {
            PyErr_Clear();
            PyErr_SetString(struct_error, "argument out of range");
            return -1;
        }
        *out = u;
        return 0;
    }
    int ovf;
    long long x = PyLong_AsLongLongAndOverflow(v, &ovf);
    if (x == -1 && PyErr_Occurred())
        return -1;
    long long lo, hi;
    switch (c) {
    case 'B': lo = 0; hi = 255; break;
    case 'b': lo = -128; hi = 127; break;
    case 'H': lo = 0; hi = 65535; break;
    case 'h': lo = -32768; hi = 32767; break;
    case 'I': lo = 0; hi = 4294967295LL; break;
    case 'i': lo = -2147483648LL; hi = 2147483647LL; break;
    default: lo = LLONG_MIN; hi = LLONG_MAX; break; /* q */
    }
    if (ovf || x < lo || x > hi) {
        PyErr_Format(struct_error, "'%c' format requires %lld <= number <= %lld", c, lo, hi);
        return -1;
    }
    *out = (uint64_t)x;
    return 0;
}

/* The frame around the payload at buf + 10 (self->size bytes): header, truncation, CRC */
static PyObject *frame_payload(const MessageWire *self, uint8_t seq, uint8_t sysid, uint8_t compid, uint8_t *buf)
{
    uint8_t *pl = buf + 10;
    int plen = self->size;
    while (plen > 1 && pl[plen - 1] == 0)  /* MAVLink 2: trailing zeros cut, one byte kept */
        plen--;
    buf[0] = 0xFD;
    buf[1] = (uint8_t)plen;
    buf[2] = 0;
    buf[3] = 0;
    buf[4] = seq;
    buf[5] = sysid;
    buf[6] = compid;
    put_le(buf + 7, self->msg_id, 3);
    uint16_t crc = x25(buf + 1, 9 + plen, self->crc_extra);
    put_le(buf + 10 + plen, crc, 2);
    return PyBytes_FromStringAndSize((const char *)buf, 12 + plen);
}

/* pack(seq, sysid, compid, *values) -> the unsigned MAVLink 2 frame (values in wire order) */
static PyObject *wire_pack(MessageWire *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != self->nvalues + 3) {
        PyErr_Format(struct_error, "pack expected %d items for packing (got %zd)", self->nvalues,
                     nargs < 3 ? 0 : nargs - 3);
        return NULL;
    }
    uint8_t buf[10 + MAV_MAX_PAYLOAD + 2];
    uint8_t *pl = buf + 10;
    uint64_t hv[3];
    for (int i = 0; i < 3; i++)
        if (pack_int('B', args[i], &hv[i]) < 0)
            return NULL;
    int off = 0;
    for (int i = 0; i < self->nvalues; i++) {
        char c = self->types[i];
        PyObject *v = args[3 + i];
        int cs = code_size(c);
        if (c == 'f' || c == 'd') {
            double x = PyFloat_AsDouble(v);
            if (x == -1.0 && PyErr_Occurred()) {
                if (PyErr_ExceptionMatches(PyExc_TypeError)) {
                    PyErr_Clear();
                    PyErr_SetString(struct_error, "required argument is not a float");
                }
                return NULL;
            }
            if (c == 'f') {
                float y = (float)x;
                if (isinf(y) && !isinf(x)) {
                    PyErr_SetString(PyExc_OverflowError, "float too large to pack with f format");
                    return NULL;
                }
                uint32_t u;
                memcpy(&u, &y, 4);
                put_le(pl + off, u, 4);
            } else {
                uint64_t u;
                memcpy(&u, &x, 8);
                put_le(pl + off, u, 8);
            }
        } else {
            uint64_t u;
            if (pack_int(c, v, &u) < 0)
                return NULL;
            put_le(pl + off, u, cs);
        }
        off += cs;
    }
    return frame_payload(self, (uint8_t)hv[0], (uint8_t)hv[1], (uint8_t)hv[2], buf);
}

/* The payload (zeros restored) of an unsigned frame of this message into pl; 0 if it is not one */
static int frame_of(const MessageWire *self, const uint8_t *d, Py_ssize_t n, uint8_t *pl)
{
    if (n < 12 || d[0] != 0xFD || d[2] || n != 12 + d[1] || get_le(d + 7, 3) != self->msg_id
        || d[1] > self->size)
        return 0;
    int plen = d[1];
    if (x25(d + 1, 9 + plen, self->crc_extra) != get_le(d + 10 + plen, 2))
        return 0;
    memcpy(pl, d + 10, (size_t)plen);
    memset(pl + plen, 0, (size_t)(self->size - plen));  /* the truncated zeros back */
    return 1;
}

/* unpack(buf) -> ((seq, sysid, compid), values) of an unsigned frame of this message, else None */
static PyObject *wire_unpack(MessageWire *self, PyObject *data)
{
    Py_buffer b;
    if (PyObject_GetBuffer(data, &b, PyBUF_SIMPLE) < 0)
        return NULL;
    const uint8_t *d = b.buf;
    Py_ssize_t n = b.len;
    PyObject *result = NULL;
    uint8_t pl[MAV_MAX_PAYLOAD];
    if (!frame_of(self, d, n, pl))
        goto none;
    PyObject *vals = PyTuple_New(self->nvalues);
    if (!vals)
        goto done;
    int off = 0;
    for (int i = 0; i < self->nvalues; i++) {
        char c = self->types[i];
        int cs = code_size(c);
        uint64_t u = get_le(pl + off, cs);
        PyObject *v;
        switch (c) {
        case 'f': { uint32_t w = (uint32_t)u; float f; memcpy(&f, &w, 4); v = PyFloat_FromDouble(f); break; }
        case 'd': { double x; memcpy(&x, &u, 8); v = PyFloat_FromDouble(x); break; }
        case 'b': v = PyLong_FromLong((int8_t)u); break;
        case 'h': v = PyLong_FromLong((int16_t)u); break;
        case 'i': v = PyLong_FromLong((int32_t)u); break;
        case 'q': v = PyLong_FromLongLong((int64_t)u); break;
        default: v = PyLong_FromUnsignedLongLong(u); break;
        }
        if (!v) {
            Py_DECREF(vals);
            goto done;
        }
        PyTuple_SET_ITEM(vals, i, v);
        off += cs;
    }
    result = Py_BuildValue("((iii)N)", d[4], d[5], d[6], vals);
    goto done;
none:
    result = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&b);
    return result;
}

static PyObject *wire_get_size(MessageWire *self, void *closure)
{
    (void)closure;
    return PyLong_FromLong(self->size);
}

static PyMethodDef wire_methods[] = {
    {"pack", (PyCFunction)(void (*)(void))wire_pack, METH_FASTCALL,
     "pack(seq, sysid, compid, *values) -> bytes: the unsigned frame (values in wire order)"},
    {"unpack", (PyCFunction)wire_unpack, METH_O,
     "unpack(buf) -> ((seq, sysid, compid), values) or None for anything but an unsigned frame of this message"},
    {NULL, NULL, 0, NULL}
};

static PyGetSetDef wire_getset[] = {
    {"size", (getter)wire_get_size, NULL, "the untruncated payload size", NULL},
    {NULL, NULL, NULL, NULL, NULL}
};

static PyTypeObject MessageWireType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hil._wire_native.MessageWire",
    .tp_basicsize = sizeof(MessageWire),
    .tp_dealloc = (destructor)wire_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "MessageWire(msg_id, crc_extra, struct_format): MAVLink 2 framing of one message type",
    .tp_methods = wire_methods,
    .tp_getset = wire_getset,
    .tp_init = (initproc)wire_init,
    .tp_new = PyType_GenericNew,
};

/* ------------------------------------------------------------------ the pose as ODOMETRY */

/* hil/mavlink/pose_link.py's mapping (see its module doc) on finite doubles only: anything
 * else returns None/False and pose_link's Python path raises or decodes it, so the errors
 * and the non-finite cases stay Python's. The math is libm's, as Python's math module's. */

#define ODO_PAYLOAD 233

static int as_double(PyObject *v, double *out)
{
    if (PyFloat_Check(v))
        *out = PyFloat_AS_DOUBLE(v);
    else if (PyLong_Check(v)) {
        *out = PyLong_AsDouble(v);
        if (*out == -1.0 && PyErr_Occurred()) {
            PyErr_Clear();
            return 0;
        }
    } else
        return 0;
    return isfinite(*out);
}

static double wrap_angle(double a)  /* pose_link.wrap_angle: a wrapped to (-pi, pi] */
{
    double r = remainder(a, 2.0 * M_PI);
    return r <= -M_PI ? r + 2.0 * M_PI : r;
}

static int put_f32(uint8_t *d, double x)
{
    float y = (float)x;
    if (isinf(y))  /* finite x too large for float32: struct's OverflowError, from Python */
        return 0;
    uint32_t u;
    memcpy(&u, &y, 4);
    put_le(d, u, 4);
    return 1;
}

/* pose_pack(wire, seq, sysid, compid, t, x, y, psi, v, w, frame_id, child_frame_id,
 *           estimator_type, quality) -> the ODOMETRY frame pack_pose makes, or None */
static PyObject *py_pose_pack(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 14 || !PyObject_TypeCheck(args[0], &MessageWireType)
        || !((MessageWire *)args[0])->is_odometry) {
        PyErr_SetString(PyExc_TypeError, "pose_pack(ODOMETRY wire, seq, sysid, compid, t, x, y, psi, v, w, "
                        "frame_id, child_frame_id, estimator_type, quality)");
        return NULL;
    }
    MessageWire *wire = (MessageWire *)args[0];
    double t, x, y, psi, v, w;
    if (!as_double(args[4], &t) || !as_double(args[5], &x) || !as_double(args[6], &y)
        || !as_double(args[7], &psi) || !as_double(args[8], &v) || !as_double(args[9], &w))
        Py_RETURN_NONE;
    double us = t * 1e6;
    if (!(t >= 0) || !(us < 18446744073709551616.0))
        Py_RETURN_NONE;
    uint64_t ids[3], consts[4];  /* after the values, as Python checks them */
    for (int i = 0; i < 3; i++)
        if (pack_int('B', args[1 + i], &ids[i]) < 0)
            return NULL;
    for (int i = 0; i < 4; i++)
        if (pack_int(i == 3 ? 'b' : 'B', args[10 + i], &consts[i]) < 0)
            return NULL;
    double yaw = wrap_angle(M_PI / 2 - psi);
    uint8_t buf[10 + ODO_PAYLOAD + 2];
    uint8_t *pl = buf + 10;
    memset(pl, 0, ODO_PAYLOAD);
    put_le(pl, (uint64_t)nearbyint(us), 8);
    const float nanf_ = (float)NAN;
    uint32_t nanbits;
    memcpy(&nanbits, &nanf_, 4);
    if (!put_f32(pl + 8, y) || !put_f32(pl + 12, x) || !put_f32(pl + 20, cos(yaw / 2))
        || !put_f32(pl + 32, sin(yaw / 2)) || !put_f32(pl + 36, v) || !put_f32(pl + 56, -w))
        Py_RETURN_NONE;
    /* z, q1, q2, vy, vz, rollspeed, pitchspeed, the covariances but [0] of each: 0.0 (zero bytes) */
    put_le(pl + 60, nanbits, 4);   /* pose_covariance[0]: unknown */
    put_le(pl + 144, nanbits, 4);  /* velocity_covariance[0] */
    pl[228] = (uint8_t)consts[0];
    pl[229] = (uint8_t)consts[1];
    pl[230] = 0;                    /* reset_counter */
    pl[231] = (uint8_t)consts[2];
    pl[232] = (uint8_t)consts[3];
    return frame_payload(wire, (uint8_t)ids[0], (uint8_t)ids[1], (uint8_t)ids[2], buf);
}

static double get_f32(const uint8_t *d)
{
    uint32_t u = (uint32_t)get_le(d, 4);
    float f;
    memcpy(&f, &u, 4);
    return f;
}

/* The pose of one datagram, as pose_unpack: 1 and *ids, *pose (a new reference) for an unsigned
 * ODOMETRY in frames (frame_id, child) with finite fields; 0 for anything but an unsigned ODOMETRY
 * frame; -1 for one in other frames or with non-finite fields; -2 with an exception set */
static int pose_of(MessageWire *wire, const uint8_t *d, Py_ssize_t n, long frame_id, long child, PyObject *make,
                   uint8_t ids[3], PyObject **pose)
{
    uint8_t pl[MAV_MAX_PAYLOAD];
    if (!frame_of(wire, d, n, pl))
        return 0;
    memcpy(ids, d + 4, 3);
    if (pl[228] != frame_id || pl[229] != child)
        return -1;
    double nx = get_f32(pl + 8), ey = get_f32(pl + 12), q0 = get_f32(pl + 20), q1 = get_f32(pl + 24),
           q2 = get_f32(pl + 28), q3 = get_f32(pl + 32), vx = get_f32(pl + 36), yawspeed = get_f32(pl + 56);
    if (!isfinite(nx) || !isfinite(ey) || !isfinite(q0) || !isfinite(q1) || !isfinite(q2) || !isfinite(q3)
        || !isfinite(vx) || !isfinite(yawspeed))
        return -1;
    double yaw = atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3));
    PyObject *vals[6] = {
        PyFloat_FromDouble((double)get_le(pl, 8) / 1e6), PyFloat_FromDouble(ey), PyFloat_FromDouble(nx),
        PyFloat_FromDouble(wrap_angle(M_PI / 2 - yaw)), PyFloat_FromDouble(vx), PyFloat_FromDouble(-yawspeed)};
    *pose = NULL;
    if (vals[0] && vals[1] && vals[2] && vals[3] && vals[4] && vals[5])
        *pose = PyObject_Vectorcall(make, vals, 6, NULL);
    for (int i = 0; i < 6; i++)
        Py_XDECREF(vals[i]);
    return *pose ? 1 : -2;
}

/* pose_unpack(wire, buf, frame_id, child_frame_id, make) -> ((seq, sysid, compid),
 * make(t, x, y, psi, v, w)); None for anything but an unsigned ODOMETRY frame; False for one in
 * other frames or with non-finite fields (pose_link's Python path says what it is) */
static PyObject *py_pose_unpack(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 5 || !PyObject_TypeCheck(args[0], &MessageWireType)
        || !((MessageWire *)args[0])->is_odometry) {
        PyErr_SetString(PyExc_TypeError, "pose_unpack(ODOMETRY wire, buf, frame_id, child_frame_id, make)");
        return NULL;
    }
    MessageWire *wire = (MessageWire *)args[0];
    long frame_id = PyLong_AsLong(args[2]), child = PyLong_AsLong(args[3]);
    if (PyErr_Occurred())
        return NULL;
    Py_buffer b;
    if (PyObject_GetBuffer(args[1], &b, PyBUF_SIMPLE) < 0)
        return NULL;
    uint8_t ids[3];
    PyObject *pose = NULL;
    int got = pose_of(wire, b.buf, b.len, frame_id, child, args[4], ids, &pose);
    PyBuffer_Release(&b);
    if (got == 0)
        Py_RETURN_NONE;
    if (got == -1)
        Py_RETURN_FALSE;
    if (got < 0)
        return NULL;
    return Py_BuildValue("((iii)N)", ids[0], ids[1], ids[2], pose);
}

/* ------------------------------------------------------------------ datagrams */

/* recv_datagrams(fd): every datagram queued on a non-blocking read of an AF_INET UDP socket,
 * as [(data, (host, port))], in arrival order; [] if none. What hil/mavlink/transport.py's
 * twin returns (poll, recvfrom(65535) while one is queued), in one recvmmsg system call for
 * up to DGRAM_VLEN datagrams instead of a poll and a recvfrom each. */
#define DGRAM_VLEN 4
#define DGRAM_MAX 65535 /* pymavlink's UDP_MAX_PACKET_LEN, what its recvfrom reads */
static uint8_t *dgram_buf; /* DGRAM_VLEN buffers of DGRAM_MAX, allocated on first use */

/* One recvmmsg of up to DGRAM_VLEN datagrams into dgram_buf, non-blocking (addrs: their senders,
 * or NULL): how many came (0: none queued, or refused), or -1 with the Python error set. An
 * EINTR runs the signal handlers and reads again, as Python's recvfrom does. */
static int dgram_recv(int fd, struct mmsghdr *msgs, struct iovec *iov, struct sockaddr_in *addrs)
{
    if (!dgram_buf && !(dgram_buf = PyMem_RawMalloc((size_t)DGRAM_VLEN * DGRAM_MAX))) {
        PyErr_NoMemory();
        return -1;
    }
    for (;;) {
        memset(msgs, 0, sizeof *msgs * DGRAM_VLEN);
        for (int i = 0; i < DGRAM_VLEN; i++) {
            iov[i].iov_base = dgram_buf + (size_t)i * DGRAM_MAX;
            iov[i].iov_len = DGRAM_MAX;
            if (addrs) {
                msgs[i].msg_hdr.msg_name = &addrs[i];
                msgs[i].msg_hdr.msg_namelen = sizeof addrs[i];
            }
            msgs[i].msg_hdr.msg_iov = &iov[i];
            msgs[i].msg_hdr.msg_iovlen = 1;
        }
        int n = recvmmsg(fd, msgs, DGRAM_VLEN, MSG_DONTWAIT, NULL);
        if (n >= 0)
            return n;
        if (errno == EINTR) {
            if (PyErr_CheckSignals() < 0)
                return -1;
            continue;
        }
        if (errno == EAGAIN || errno == EWOULDBLOCK || errno == ECONNREFUSED)
            return 0;
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
}

static PyObject *py_recv_datagrams(PyObject *mod, PyObject *arg)
{
    int fd = (int)PyLong_AsLong(arg);
    if (fd == -1 && PyErr_Occurred())
        return NULL;
    PyObject *out = PyList_New(0);
    if (!out)
        return NULL;
    struct mmsghdr msgs[DGRAM_VLEN];
    struct iovec iov[DGRAM_VLEN];
    struct sockaddr_in addrs[DGRAM_VLEN];
    for (;;) {
        int n = dgram_recv(fd, msgs, iov, addrs);
        if (n < 0)
            goto fail;
        for (int i = 0; i < n; i++) {
            char host[INET_ADDRSTRLEN];
            if (addrs[i].sin_family != AF_INET || !inet_ntop(AF_INET, &addrs[i].sin_addr, host, sizeof host)) {
                PyErr_SetString(PyExc_OSError, "recv_datagrams: not an AF_INET datagram");
                goto fail;
            }
            PyObject *item = Py_BuildValue("(y#(si))", (const char *)iov[i].iov_base, (Py_ssize_t)msgs[i].msg_len,
                                           host, (int)ntohs(addrs[i].sin_port));
            if (!item || PyList_Append(out, item) < 0) {
                Py_XDECREF(item);
                goto fail;
            }
            Py_DECREF(item);
        }
        if (n < DGRAM_VLEN)
            break;
    }
    return out;
fail:
    Py_DECREF(out);
    return NULL;
}

/* recv_poses(fd, wire, frame_id, child_frame_id, make): every datagram queued on a non-blocking
 * UDP socket, in arrival order, each decoded as pose_unpack would: (seq, sysid, compid, pose,
 * data) for an unsigned ODOMETRY in those frames with finite fields, else the datagram's bytes
 * (for the Python path to say what it is); [] if none. The pose receiver's step in one call: one
 * recvmmsg for up to DGRAM_VLEN datagrams, no sender addresses (a listen-only endpoint answers
 * nobody). Twin: hil/mavlink/pose_link.py's recv_poses. */
static PyObject *py_recv_poses(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 5 || !PyObject_TypeCheck(args[1], &MessageWireType)
        || !((MessageWire *)args[1])->is_odometry) {
        PyErr_SetString(PyExc_TypeError, "recv_poses(fd, ODOMETRY wire, frame_id, child_frame_id, make)");
        return NULL;
    }
    int fd = (int)PyLong_AsLong(args[0]);
    long frame_id = PyLong_AsLong(args[2]), child = PyLong_AsLong(args[3]);
    if (PyErr_Occurred())
        return NULL;
    MessageWire *wire = (MessageWire *)args[1];
    PyObject *out = PyList_New(0);
    if (!out)
        return NULL;
    struct mmsghdr msgs[DGRAM_VLEN];
    struct iovec iov[DGRAM_VLEN];
    for (;;) {
        int n = dgram_recv(fd, msgs, iov, NULL);
        if (n < 0)
            goto fail;
        for (int i = 0; i < n; i++) {
            const uint8_t *d = iov[i].iov_base;
            Py_ssize_t len = (Py_ssize_t)msgs[i].msg_len;
            PyObject *data = PyBytes_FromStringAndSize((const char *)d, len), *item;
            if (!data)
                goto fail;
            uint8_t ids[3];
            PyObject *pose = NULL;
            int got = pose_of(wire, d, len, frame_id, child, args[4], ids, &pose);
            if (got == -2) {
                Py_DECREF(data);
                goto fail;
            }
            if (got == 1)
                item = Py_BuildValue("(iiiNN)", ids[0], ids[1], ids[2], pose, data);
            else
                item = data;
            if (!item || PyList_Append(out, item) < 0) {
                Py_XDECREF(item);
                goto fail;
            }
            Py_DECREF(item);
        }
        if (n < DGRAM_VLEN)
            break;
    }
    return out;
fail:
    Py_DECREF(out);
    return NULL;
}

/* ------------------------------------------------------------------ socket bus records */

/* can_frames(record, cls, channel, own_id, peers): the frames of one ddmr_socket broker record
 * (k fixed-size FRAME structs, hil/canbus/broker.py: "<dHBBI64s", 80 bytes) as cls instances
 * (hil/canbus/unix_socket.py's Frame, a can.Message), with the same slots set to the same
 * values as UnixSocketBus._decode, its Python twin: what Message.__init__(check=False) sets,
 * and sender = peers.get(origin). The caller checks len(record) % 80 == 0. */
#define REC_FRAME 80
enum { RF_EXTENDED = 0x01, RF_REMOTE = 0x02, RF_ERROR = 0x04, RF_FD = 0x08, RF_BRS = 0x10, RF_ESI = 0x20 };
static PyObject *s_sender, *s_timestamp, *s_arbitration_id, *s_is_extended_id, *s_is_remote_frame,
    *s_is_error_frame, *s_channel, *s_dlc, *s_data, *s_is_fd, *s_is_rx, *s_bitrate_switch,
    *s_error_state_indicator, *s_pid, *s_node_id;

static int intern_frame_names(void)
{
#define INTERN(v) if (!(s_##v = PyUnicode_InternFromString(#v))) return -1
    INTERN(sender); INTERN(timestamp); INTERN(arbitration_id); INTERN(is_extended_id);
    INTERN(is_remote_frame); INTERN(is_error_frame); INTERN(channel); INTERN(dlc); INTERN(data);
    INTERN(is_fd); INTERN(is_rx); INTERN(bitrate_switch); INTERN(error_state_indicator);
    INTERN(pid); INTERN(node_id);
#undef INTERN
    return 0;
}

static int set_steal(PyObject *obj, PyObject *name, PyObject *value)
{
    if (!value)
        return -1;
    int rc = PyObject_SetAttr(obj, name, value);
    Py_DECREF(value);
    return rc;
}

static PyObject *one_frame(PyTypeObject *cls, const uint8_t *f, PyObject *channel, long own_id, PyObject *peers)
{
    double ts;
    uint64_t ts_bits = get_le(f, 8); /* the struct's "<", whatever the host's byte order */
    memcpy(&ts, &ts_bits, 8);
    unsigned origin = (unsigned)get_le(f + 8, 2), arb = (unsigned)get_le(f + 12, 4);
    uint8_t flags = f[10], length = f[11];
    PyObject *obj = cls->tp_alloc(cls, 0);
    if (!obj)
        return NULL;
    PyObject *key = PyLong_FromLong(origin);
    if (!key)
        goto fail;
    PyObject *sender = PyDict_GetItemWithError(peers, key); /* borrowed */
    Py_DECREF(key);
    if (!sender) {
        if (PyErr_Occurred())
            goto fail;
        sender = Py_None;
    }
    int remote = flags & RF_REMOTE;
    Py_ssize_t n = length < 64 ? length : 64;
    if (PyObject_SetAttr(obj, s_sender, sender) < 0
        || set_steal(obj, s_timestamp, PyFloat_FromDouble(ts)) < 0
        || set_steal(obj, s_arbitration_id, PyLong_FromUnsignedLong(arb)) < 0
        || PyObject_SetAttr(obj, s_is_extended_id, (flags & RF_EXTENDED) ? Py_True : Py_False) < 0
        || PyObject_SetAttr(obj, s_is_remote_frame, remote ? Py_True : Py_False) < 0
        || PyObject_SetAttr(obj, s_is_error_frame, (flags & RF_ERROR) ? Py_True : Py_False) < 0
        || PyObject_SetAttr(obj, s_channel, channel) < 0
        || set_steal(obj, s_dlc, PyLong_FromLong(length)) < 0
        || set_steal(obj, s_data, PyByteArray_FromStringAndSize(remote ? "" : (const char *)f + 16, remote ? 0 : n)) < 0
        || PyObject_SetAttr(obj, s_is_fd, (flags & RF_FD) ? Py_True : Py_False) < 0
        || PyObject_SetAttr(obj, s_is_rx, (long)origin != own_id ? Py_True : Py_False) < 0
        || PyObject_SetAttr(obj, s_bitrate_switch, (flags & RF_BRS) ? Py_True : Py_False) < 0
        || PyObject_SetAttr(obj, s_error_state_indicator, (flags & RF_ESI) ? Py_True : Py_False) < 0)
        goto fail;
    return obj;
fail:
    Py_DECREF(obj);
    return NULL;
}

static PyObject *py_can_frames(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "can_frames(record, cls, channel, own_id, peers)");
        return NULL;
    }
    Py_buffer buf;
    if (!PyType_Check(args[1]) || !PyDict_Check(args[4])) {
        PyErr_SetString(PyExc_TypeError, "can_frames: cls must be a type and peers a dict");
        return NULL;
    }
    long own_id = PyLong_AsLong(args[3]);
    if (own_id == -1 && PyErr_Occurred())
        return NULL;
    if (PyObject_GetBuffer(args[0], &buf, PyBUF_SIMPLE) < 0)
        return NULL;
    PyObject *out = NULL;
    if (buf.len % REC_FRAME) {
        PyErr_Format(PyExc_ValueError, "can_frames: a %zd-byte record is not whole %d-byte frames", buf.len, REC_FRAME);
        goto done;
    }
    Py_ssize_t k = buf.len / REC_FRAME;
    out = PyList_New(k);
    if (!out)
        goto done;
    for (Py_ssize_t i = 0; i < k; i++) {
        PyObject *fr = one_frame((PyTypeObject *)args[1], (const uint8_t *)buf.buf + i * REC_FRAME, args[2], own_id,
                                 args[4]);
        if (!fr) {
            Py_CLEAR(out);
            goto done;
        }
        PyList_SET_ITEM(out, i, fr);
    }
done:
    PyBuffer_Release(&buf);
    return out;
}

/* frame_rows(frames, start, t, wall, sender, direction, label, raw_row, decoded, memo, make) -> index:
 * the runner's CAN frame log (hil.runner._FrameLog, its Python twin) from frames[start] on, each
 * frame's raw row raw_row(t, t, wall, arbitration_id, is_extended, is_fd, dlc, data hex, sender
 * label, sender pid, sender node id, direction) and, for a frame id decoded[id] holds as
 * (FrameLayout, writer, name), its decoded row writer(t, t, *signals as floats in DBC order, crc_ok,
 * direction): the same values the twin passes to the same writers. decoded[id] None: a frame id
 * the DBC lacks (raw row only). It stops at a frame it leaves to the twin (an id not in decoded,
 * data neither bytes nor bytearray) and returns that frame's index (len(frames): all done).
 * label: guard.label(msg, sender) for the sender label, or None for sender itself.
 * decoded[id] is (FrameLayout, writer, name); memo (a list, or None) gets (msg, make(name, signals,
 * crc_ok)) for each frame decoded here that it does not hold yet: the step's decode memo
 * (hil.runner._Decodes), the signals dict as FrameLayout.decode gives it. */
static double value_double(const Signal *s, uint64_t raw)
{
    int64_t r = (int64_t)((raw >> s->shift) & s->mask);
    if (s->is_crc)
        return (double)r;
    if (s->is_signed) {
        int64_t sign = (int64_t)1 << (s->length - 1);
        r = (r ^ sign) - sign;
    }
    if (s->linear == 2)  /* value_of's int, then float() of it */
        return (double)(r * (int64_t)s->scale + (int64_t)s->offset);
    if (s->linear)
        return (double)r * s->scale + s->offset;
    return (double)r;
}

static const char HEXDIGITS[] = "0123456789abcdef";

/* 1: logged; 0: left to the twin; -1: an error */
/* memo gets (msg, make(name, {signal: value}, crc_ok)) unless it holds msg already; -1 on an error */
static int remember(PyObject *memo, PyObject *make, PyObject *msg, PyObject *name, const FrameLayout *lay,
                    uint64_t raw, int crc_ok)
{
    for (Py_ssize_t i = 0; i < PyList_GET_SIZE(memo); i++) {
        PyObject *it = PyList_GET_ITEM(memo, i);
        if (PyTuple_CheckExact(it) && PyTuple_GET_SIZE(it) == 2 && PyTuple_GET_ITEM(it, 0) == msg)
            return 0;
    }
    PyObject *signals = PyDict_New();
    if (!signals)
        return -1;
    for (int i = 0; i < lay->nsig; i++) {
        PyObject *v = value_of(&lay->sig[i], raw);
        if (!v || PyDict_SetItem(signals, lay->sig[i].name, v) < 0) {
            Py_XDECREF(v);
            Py_DECREF(signals);
            return -1;
        }
        Py_DECREF(v);
    }
    PyObject *ma[3] = {name, signals, crc_ok ? Py_True : Py_False};
    PyObject *dec = PyObject_Vectorcall(make, ma, 3, NULL);
    Py_DECREF(signals);
    if (!dec)
        return -1;
    PyObject *pair = PyTuple_Pack(2, msg, dec);
    Py_DECREF(dec);
    if (!pair)
        return -1;
    int rc = PyList_Append(memo, pair);
    Py_DECREF(pair);
    return rc;
}

static int frame_row(PyObject *msg, PyObject *t, PyObject *wall, PyObject *sender, PyObject *direction,
                     PyObject *label, PyObject *raw_row, PyObject *decoded, PyObject *memo, PyObject *make)
{
    int rc = -1;
    PyObject *arb = NULL, *ext = NULL, *fd = NULL, *dlc = NULL, *data = NULL, *node = NULL, *pid = NULL,
             *nid = NULL, *hex = NULL, *lab = NULL, *res = NULL, *entry = NULL;
    if (!(arb = PyObject_GetAttr(msg, s_arbitration_id)) || !(ext = PyObject_GetAttr(msg, s_is_extended_id))
        || !(data = PyObject_GetAttr(msg, s_data)))
        goto done;
    int is_ext = PyObject_IsTrue(ext);
    if (is_ext < 0)
        goto done;
    const uint8_t *d;
    Py_ssize_t n;
    if (PyByteArray_CheckExact(data)) {
        d = (const uint8_t *)PyByteArray_AS_STRING(data);
        n = PyByteArray_GET_SIZE(data);
    } else if (PyBytes_CheckExact(data)) {
        d = (const uint8_t *)PyBytes_AS_STRING(data);
        n = PyBytes_GET_SIZE(data);
    } else {
        rc = 0;
        goto done;
    }
    if (!is_ext) {
        entry = PyDict_GetItemWithError(decoded, arb); /* borrowed */
        if (!entry) {
            rc = PyErr_Occurred() ? -1 : 0;
            goto done;
        }
        Py_INCREF(entry);
        if (entry != Py_None && !(PyTuple_CheckExact(entry) && PyTuple_GET_SIZE(entry) == 3
                                  && Py_IS_TYPE(PyTuple_GET_ITEM(entry, 0), &FrameLayoutType))) {
            PyErr_SetString(PyExc_TypeError, "frame_rows: decoded[id] must be (FrameLayout, writer, name) or None");
            goto done;
        }
    }
    if (!(fd = PyObject_GetAttr(msg, s_is_fd)) || !(dlc = PyObject_GetAttr(msg, s_dlc)))
        goto done;
    int is_fd = PyObject_IsTrue(fd);
    if (is_fd < 0)
        goto done;
    if (!(hex = PyUnicode_New(2 * n, 127)))
        goto done;
    Py_UCS1 *h = PyUnicode_1BYTE_DATA(hex);
    for (Py_ssize_t i = 0; i < n; i++) {
        h[2 * i] = HEXDIGITS[d[i] >> 4];
        h[2 * i + 1] = HEXDIGITS[d[i] & 15];
    }
    if (_PyObject_LookupAttr(msg, s_sender, &node) < 0)
        goto done;
    if (node == Py_None)
        Py_CLEAR(node);
    if (node) {
        if (!(pid = PyObject_GetAttr(node, s_pid)) || !(nid = PyObject_GetAttr(node, s_node_id)))
            goto done;
    } else {
        pid = PyLong_FromLong(0);
        nid = PyLong_FromLong(0);
        if (!pid || !nid)
            goto done;
    }
    if (label != Py_None) {
        PyObject *la[2] = {msg, sender};
        if (!(lab = PyObject_Vectorcall(label, la, 2, NULL)))
            goto done;
    } else {
        lab = Py_NewRef(sender);
    }
    PyObject *ra[12] = {t, t, wall, arb, is_ext ? Py_True : Py_False, is_fd ? Py_True : Py_False, dlc, hex, lab,
                        pid, nid, direction};
    if (!(res = PyObject_Vectorcall(raw_row, ra, 12, NULL)))
        goto done;
    Py_CLEAR(res);
    if (entry && entry != Py_None) {
        const FrameLayout *lay = (const FrameLayout *)PyTuple_GET_ITEM(entry, 0);
        if (n == lay->nbytes) {
            uint64_t raw = 0;
            for (int i = 0; i < lay->nbytes; i++)
                raw |= (uint64_t)d[lay->big ? lay->nbytes - 1 - i : i] << (8 * i);
            int crc_ok = lay->with_crc ? crc8_data(lay->crc_init, d, 7) == d[7] : 1;
            PyObject *args[2 + 64 + 2];
            int k = lay->nsig < 64 ? lay->nsig : 64, a = 0;
            args[a++] = t;
            args[a++] = t;
            for (int i = 0; i < k; i++) {
                if (!(args[a] = PyFloat_FromDouble(value_double(&lay->sig[i], raw)))) {
                    for (int j = 2; j < a; j++)
                        Py_DECREF(args[j]);
                    goto done;
                }
                a++;
            }
            args[a++] = PyLong_FromLong(crc_ok); /* a small int: never NULL */
            args[a++] = direction;
            res = PyObject_Vectorcall(PyTuple_GET_ITEM(entry, 1), args, a, NULL);
            for (int j = 2; j < a - 1; j++)
                Py_DECREF(args[j]);
            if (!res)
                goto done;
            if (memo != Py_None && remember(memo, make, msg, PyTuple_GET_ITEM(entry, 2), lay, raw, crc_ok) < 0)
                goto done;
        }
    }
    rc = 1;
done:
    Py_XDECREF(arb); Py_XDECREF(ext); Py_XDECREF(fd); Py_XDECREF(dlc); Py_XDECREF(data); Py_XDECREF(node);
    Py_XDECREF(pid); Py_XDECREF(nid); Py_XDECREF(hex); Py_XDECREF(lab); Py_XDECREF(res); Py_XDECREF(entry);
    return rc;
}

static PyObject *py_frame_rows(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 11 || !PyList_CheckExact(args[0]) || !PyDict_CheckExact(args[8])
        || !(args[9] == Py_None || PyList_CheckExact(args[9]))) {
        PyErr_SetString(PyExc_TypeError, "frame_rows(frames: list, start, t, wall, sender, direction, label, "
                                         "raw_row, decoded: dict, memo: list | None, make)");
        return NULL;
    }
    Py_ssize_t i = PyLong_AsSsize_t(args[1]);
    if (i == -1 && PyErr_Occurred())
        return NULL;
    if (i < 0)
        i = 0;
    for (; i < PyList_GET_SIZE(args[0]); i++) {
        PyObject *msg = PyList_GET_ITEM(args[0], i);
        Py_INCREF(msg); /* the writers run Python code: the list may change under us */
        int rc = frame_row(msg, args[2], args[3], args[4], args[5], args[6], args[7], args[8], args[9], args[10]);
        Py_DECREF(msg);
        if (rc < 0)
            return NULL;
        if (rc == 0)
            break;
    }
    return PyLong_FromSsize_t(i);
}

/* ------------------------------------------------------------------ module */

/* ------------------------------------------------------------------ the sim side's step frames */

/* sim_frames(sync, feedback, cls, k, t, v, w, noise_v, noise_w, d, r, counter_modulo,
 *            fault_timeout, fault_disabled, fault_bad_command, fault_saturated) -> (feedback, sync):
 * hil.sim.SimSide.outgoing's frames in one call (its Python twin: outgoing's arithmetic, then
 * FrameCodec.wheel_feedback and FrameCodec.sync). sync, feedback: their FrameLayouts; cls:
 * can.Message, made as its __init__(check=False) makes it (the same slots, the same values).
 * The wheel encoders see the noisy body velocities through the true geometry:
 *   v_m = v + noise_v, w_m = w + noise_w, omega_L = (v_m - d w_m) / r, omega_R = (v_m + d w_m) / r
 * (the same double operations, in the same order); the Sync carries round(t * 1e6) mod 2^32
 * (round half even, as Python's round) and the feedback counter k mod counter_modulo. An
 * encode error (NaN) is the layout's, as on the twin's path; a value of another type (not an exact
 * float, int or bool) or a sim time beyond +-2^53 us: None, and the twin makes the frames. */
static PyObject *sim_message(PyTypeObject *cls, unsigned arb, PyObject *bytes)
{
    if (!bytes)
        return NULL;
    PyObject *obj = cls->tp_alloc(cls, 0);
    if (!obj) {
        Py_DECREF(bytes);
        return NULL;
    }
    Py_ssize_t n = PyBytes_GET_SIZE(bytes);
    PyObject *data = PyByteArray_FromStringAndSize(PyBytes_AS_STRING(bytes), n);
    Py_DECREF(bytes);
    if (set_steal(obj, s_timestamp, PyFloat_FromDouble(0.0)) < 0
        || set_steal(obj, s_arbitration_id, PyLong_FromUnsignedLong(arb)) < 0
        || PyObject_SetAttr(obj, s_is_extended_id, Py_False) < 0
        || PyObject_SetAttr(obj, s_is_remote_frame, Py_False) < 0
        || PyObject_SetAttr(obj, s_is_error_frame, Py_False) < 0
        || PyObject_SetAttr(obj, s_channel, Py_None) < 0
        || PyObject_SetAttr(obj, s_is_fd, Py_False) < 0
        || PyObject_SetAttr(obj, s_is_rx, Py_True) < 0
        || PyObject_SetAttr(obj, s_bitrate_switch, Py_False) < 0
        || PyObject_SetAttr(obj, s_error_state_indicator, Py_False) < 0
        || set_steal(obj, s_data, data) < 0
        || set_steal(obj, s_dlc, PyLong_FromSsize_t(n)) < 0) {
        Py_DECREF(obj);
        return NULL;
    }
    return obj;
}

static PyObject *py_sim_frames(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 16) {
        PyErr_SetString(PyExc_TypeError, "sim_frames(sync, feedback, cls, k, t, v, w, noise_v, noise_w, d, r, "
                                         "counter_modulo, fault_timeout, fault_disabled, fault_bad_command, "
                                         "fault_saturated)");
        return NULL;
    }
    if (!PyObject_TypeCheck(args[0], &FrameLayoutType) || !PyObject_TypeCheck(args[1], &FrameLayoutType)
        || !PyType_Check(args[2])) {
        PyErr_SetString(PyExc_TypeError, "sim_frames: sync and feedback must be FrameLayouts and cls a type");
        return NULL;
    }
    FrameLayout *sync = (FrameLayout *)args[0], *feedback = (FrameLayout *)args[1];
    PyTypeObject *cls = (PyTypeObject *)args[2];
    /* anything but exact floats, bools and ints in range: None, and the twin takes the step */
    if (!PyLong_CheckExact(args[3]) || !PyLong_CheckExact(args[11]))
        Py_RETURN_NONE;
    int ovf;
    long long k = PyLong_AsLongLongAndOverflow(args[3], &ovf);
    if (ovf || k < 0 || k > (1LL << 53))
        Py_RETURN_NONE;
    long long modulo = PyLong_AsLongLongAndOverflow(args[11], &ovf);
    if (ovf || modulo <= 0)
        Py_RETURN_NONE;
    double x[7];
    for (int i = 0; i < 7; i++) {
        if (!PyFloat_CheckExact(args[4 + i]))
            Py_RETURN_NONE;
        x[i] = PyFloat_AS_DOUBLE(args[4 + i]);
    }
    for (int i = 12; i < 16; i++)
        if (!PyBool_Check(args[i]))
            Py_RETURN_NONE;
    double t = x[0], v = x[1], w = x[2], nv = x[3], nw = x[4], d = x[5], r = x[6];
    double us = t * 1e6;
    if (!isfinite(us) || fabs(us) > TWO53)
        Py_RETURN_NONE;
    double v_m = v + nv, w_m = w + nw;
    double omega_L = (v_m - d * w_m) / r, omega_R = (v_m + d * w_m) / r;
    long long t_us = (long long)nearbyint(us) % (1LL << 32), counter = k % modulo;
    if (t_us < 0) t_us += 1LL << 32; /* Python's %: never negative */
    if (counter < 0) counter += modulo;
    PyObject *fb_args[7] = {PyFloat_FromDouble(omega_L), PyFloat_FromDouble(omega_R), PyLong_FromLongLong(counter),
                            NULL, NULL, NULL, NULL};
    PyObject *fb = NULL, *sy = NULL, *out = NULL;
    for (int i = 0; i < 4; i++)
        fb_args[3 + i] = PyLong_FromLong(args[12 + i] == Py_True);
    for (int i = 0; i < 7; i++)
        if (!fb_args[i])
            goto done;
    fb = sim_message(cls, feedback->frame_id, layout_encode(feedback, fb_args, 7));
    if (!fb)
        goto done;
    PyObject *sync_args[2] = {args[3], PyLong_FromLongLong(t_us)};
    if (!sync_args[1])
        goto done;
    sy = sim_message(cls, sync->frame_id, layout_encode(sync, sync_args, 2));
    Py_DECREF(sync_args[1]);
    if (!sy)
        goto done;
    out = PyTuple_Pack(2, fb, sy);
done:
    for (int i = 0; i < 7; i++)
        Py_XDECREF(fb_args[i]);
    Py_XDECREF(fb);
    Py_XDECREF(sy);
    return out;
}

/* cls made as a plain dataclass __init__ makes it: object.__new__(cls), then each field set in
 * order (hil/sim.py checks that cls is such a class and passes its field names). */
static PyObject *plain_instance(PyObject *cls, PyObject *fields, PyObject *const *values)
{
    static PyObject *empty;
    if (!empty && !(empty = PyTuple_New(0)))
        return NULL;
    PyObject *obj = PyBaseObject_Type.tp_new((PyTypeObject *)cls, empty, NULL);
    if (!obj)
        return NULL;
    for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(fields); i++)
        if (PyObject_GenericSetAttr(obj, PyTuple_GET_ITEM(fields, i), values[i]) < 0) {
            Py_DECREF(obj);
            return NULL;
        }
    return obj;
}

/* sim_outgoing(<sim_frames' 16 arguments>, x, y, psi, step_out, step_out_fields, pose, pose_fields)
 * -> step_out(k, t, sync, feedback, pose(t, x, y, psi, v, w)), or None where sim_frames says None:
 * hil.sim.SimSide.outgoing's return in one call (its twin: the same lines in Python). step_out and
 * pose: plain dataclasses (hil/sim.py checks), with their field names in order. */
static PyObject *py_sim_outgoing(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 23) {
        PyErr_SetString(PyExc_TypeError, "sim_outgoing(<sim_frames' 16 arguments>, x, y, psi, step_out, "
                                         "step_out_fields, pose, pose_fields)");
        return NULL;
    }
    PyObject *const *more = args + 16;
    if (!PyType_Check(more[3]) || !PyTuple_CheckExact(more[4]) || PyTuple_GET_SIZE(more[4]) != 5
        || !PyType_Check(more[5]) || !PyTuple_CheckExact(more[6]) || PyTuple_GET_SIZE(more[6]) != 6) {
        PyErr_SetString(PyExc_TypeError, "sim_outgoing: step_out and pose must be classes, with 5 and 6 field names");
        return NULL;
    }
    PyObject *frames = py_sim_frames(mod, args, 16);
    if (!frames || frames == Py_None)
        return frames;
    PyObject *out = NULL;
    PyObject *pose_values[6] = {args[4], more[0], more[1], more[2], args[5], args[6]}; /* t, x, y, psi, v, w */
    PyObject *pose = plain_instance(more[5], more[6], pose_values);
    if (pose) {
        PyObject *so_values[5] = {args[3], args[4], PyTuple_GET_ITEM(frames, 1), PyTuple_GET_ITEM(frames, 0), pose};
        out = plain_instance(more[3], more[4], so_values);
        Py_DECREF(pose);
    }
    Py_DECREF(frames);
    return out;
}

/* sim_rows(plant_row, reference_row, drive_row, sample_xy, status_values, count_values, o, t, tau_L,
 *          tau_R, xi, tau_max, scale_mass, scale_inertia, scale_friction) -> None: the per-step rows of
 * hil.sim.SimSide.advance in one call (its Python twin: advance's lines between the drives' torques
 * and the plant step), each writer called with the values the twin passes, in the twin's order:
 *   plant_row(t, t, o.x, o.y, o.psi, o.v, o.w, o.omega_L, o.omega_R, sat_L, sat_R, o.tau_L_applied,
 *             o.tau_R_applied, xi, xi, scale_mass, scale_inertia, scale_friction)
 *   (x_ref, y_ref), _, _ = sample_xy(t); reference_row(t, t, x_ref, y_ref)
 *   drive_row(t, *status_values(t), *count_values())
 * sat_*: tau_* saturated at +-tau_max as the twin's comparisons give it (NaN passes). tau_L, tau_R
 * or tau_max not an exact float: False, nothing written, and the caller takes the twin. */
static PyObject *s_x, *s_y, *s_psi, *s_v, *s_w, *s_omega_L, *s_omega_R, *s_tau_L_applied, *s_tau_R_applied;

static PyObject *saturated(PyObject *tau, PyObject *tau_max)
{
    double v = PyFloat_AS_DOUBLE(tau), m = PyFloat_AS_DOUBLE(tau_max);
    if (v > m) {
        Py_INCREF(tau_max);
        return tau_max;
    }
    if (v < -m)
        return PyFloat_FromDouble(-m);
    Py_INCREF(tau);
    return tau;
}

static PyObject *call_row(PyObject *row, PyObject *const *args, Py_ssize_t n)
{
    PyObject *r = PyObject_Vectorcall(row, args, (size_t)n, NULL);
    if (!r)
        return NULL;
    Py_DECREF(r);
    return Py_None;
}

static PyObject *py_sim_rows(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 15) {
        PyErr_SetString(PyExc_TypeError, "sim_rows(plant_row, reference_row, drive_row, sample_xy, status_values, "
                                         "count_values, o, t, tau_L, tau_R, xi, tau_max, scale_mass, "
                                         "scale_inertia, scale_friction)");
        return NULL;
    }
    PyObject *o = args[6], *t = args[7], *xi = args[10], *tau_max = args[11];
    if (!PyFloat_CheckExact(args[8]) || !PyFloat_CheckExact(args[9]) || !PyFloat_CheckExact(tau_max))
        Py_RETURN_FALSE; /* nothing written: the twin writes the rows */
    if (!s_x) {
#define INTERN(v) if (!(s_##v = PyUnicode_InternFromString(#v))) return NULL
        INTERN(x); INTERN(y); INTERN(psi); INTERN(v); INTERN(w); INTERN(omega_L); INTERN(omega_R);
        INTERN(tau_L_applied); INTERN(tau_R_applied);
#undef INTERN
    }
    PyObject *names[9] = {s_x, s_y, s_psi, s_v, s_w, s_omega_L, s_omega_R, s_tau_L_applied, s_tau_R_applied};
    PyObject *row[18] = {NULL};
    PyObject *res = NULL, *sample = NULL, *seq = NULL, *xy = NULL, *vals = NULL, *counts = NULL;
    PyObject **drive = NULL;
    /* the values the twin reads, in its order: o's fields, then the saturation */
    for (int i = 0; i < 7; i++)
        if (!(row[2 + i] = PyObject_GetAttr(o, names[i])))
            goto done;
    if (!(row[9] = saturated(args[8], tau_max)) || !(row[10] = saturated(args[9], tau_max)))
        goto done;
    for (int i = 0; i < 2; i++)
        if (!(row[11 + i] = PyObject_GetAttr(o, names[7 + i])))
            goto done;
    PyObject *shared[7] = {t, t, xi, xi, args[12], args[13], args[14]};
    int at[7] = {0, 1, 13, 14, 15, 16, 17};
    for (int i = 0; i < 7; i++) {
        Py_INCREF(shared[i]);
        row[at[i]] = shared[i];
    }
    if (!call_row(args[0], row, 18))
        goto done;
    /* (x_ref, y_ref), _, _ = sample_xy(t) */
    if (!(sample = PyObject_Vectorcall(args[3], &t, 1, NULL)))
        goto done;
    if (!(seq = PySequence_Fast(sample, "cannot unpack non-iterable object")))
        goto done;
    if (PySequence_Fast_GET_SIZE(seq) != 3) {
        Py_ssize_t got = PySequence_Fast_GET_SIZE(seq);
        if (got > 3)
            PyErr_SetString(PyExc_ValueError, "too many values to unpack (expected 3)");
        else
            PyErr_Format(PyExc_ValueError, "not enough values to unpack (expected 3, got %zd)", got);
        goto done;
    }
    if (!(xy = PySequence_Fast(PySequence_Fast_GET_ITEM(seq, 0), "cannot unpack non-iterable object")))
        goto done;
    if (PySequence_Fast_GET_SIZE(xy) != 2) {
        Py_ssize_t got = PySequence_Fast_GET_SIZE(xy);
        if (got > 2)
            PyErr_SetString(PyExc_ValueError, "too many values to unpack (expected 2)");
        else
            PyErr_Format(PyExc_ValueError, "not enough values to unpack (expected 2, got %zd)", got);
        goto done;
    }
    PyObject *ref[4] = {t, t, PySequence_Fast_GET_ITEM(xy, 0), PySequence_Fast_GET_ITEM(xy, 1)};
    if (!call_row(args[1], ref, 4))
        goto done;
    /* drive_row(t, *status_values(t), *count_values()) */
    if (!(vals = PyObject_Vectorcall(args[4], &t, 1, NULL)) || !(counts = PyObject_CallNoArgs(args[5])))
        goto done;
    Py_SETREF(vals, PySequence_Fast(vals, "status values must be a sequence"));
    if (!vals)
        goto done;
    Py_SETREF(counts, PySequence_Fast(counts, "count values must be a sequence"));
    if (!counts)
        goto done;
    Py_ssize_t nv = PySequence_Fast_GET_SIZE(vals), nc = PySequence_Fast_GET_SIZE(counts);
    if (!(drive = PyMem_Malloc(sizeof(PyObject *) * (size_t)(1 + nv + nc)))) {
        PyErr_NoMemory();
        goto done;
    }
    drive[0] = t;
    for (Py_ssize_t i = 0; i < nv; i++)
        drive[1 + i] = PySequence_Fast_GET_ITEM(vals, i);
    for (Py_ssize_t i = 0; i < nc; i++)
        drive[1 + nv + i] = PySequence_Fast_GET_ITEM(counts, i);
    if (!call_row(args[2], drive, 1 + nv + nc))
        goto done;
    res = Py_None;
    Py_INCREF(res);
done:
    for (int i = 0; i < 18; i++)
        Py_XDECREF(row[i]);
    Py_XDECREF(sample);
    Py_XDECREF(seq);
    Py_XDECREF(xy);
    Py_XDECREF(vals);
    Py_XDECREF(counts);
    PyMem_Free(drive);
    return res;
}

static PyMethodDef module_methods[] = {
    {"pose_pack", (PyCFunction)(void (*)(void))py_pose_pack, METH_FASTCALL,
     "pose_pack(wire, seq, sysid, compid, t, x, y, psi, v, w, frame_id, child_frame_id, estimator_type, quality)"},
    {"pose_unpack", (PyCFunction)(void (*)(void))py_pose_unpack, METH_FASTCALL,
     "pose_unpack(wire, buf, frame_id, child_frame_id, make) -> ((seq, sysid, compid), pose) | None | False"},
    {"can_frames", (PyCFunction)(void (*)(void))py_can_frames, METH_FASTCALL,
     "can_frames(record, cls, channel, own_id, peers) -> [cls]: the frames of one ddmr_socket broker record"},
    {"recv_poses", (PyCFunction)(void (*)(void))py_recv_poses, METH_FASTCALL,
     "recv_poses(fd, wire, frame_id, child_frame_id, make) -> [(seq, sysid, compid, pose, data) | data]"},
    {"recv_datagrams", py_recv_datagrams, METH_O,
     "recv_datagrams(fd) -> [(data, (host, port))]: the datagrams queued on an AF_INET UDP socket, not waiting"},
    {"frame_rows", (PyCFunction)(void (*)(void))py_frame_rows, METH_FASTCALL,
     "frame_rows(frames, start, t, wall, sender, direction, label, raw_row, decoded, memo, make) -> index: "
     "the frame log's rows"},
    {"sim_frames", (PyCFunction)(void (*)(void))py_sim_frames, METH_FASTCALL,
     "sim_frames(sync, feedback, cls, k, t, v, w, noise_v, noise_w, d, r, counter_modulo, fault_timeout, "
     "fault_disabled, fault_bad_command, fault_saturated) -> (feedback, sync): the sim side's step frames"},
    {"sim_outgoing", (PyCFunction)(void (*)(void))py_sim_outgoing, METH_FASTCALL,
     "sim_outgoing(<sim_frames' 16 arguments>, x, y, psi, step_out, step_out_fields, pose, pose_fields) -> "
     "step_out | None: the sim side's outgoing step"},
    {"sim_rows", (PyCFunction)(void (*)(void))py_sim_rows, METH_FASTCALL,
     "sim_rows(plant_row, reference_row, drive_row, sample_xy, status_values, count_values, o, t, tau_L, tau_R, "
     "xi, tau_max, scale_mass, scale_inertia, scale_friction): the sim side's per-step rows"},
    {"crc8", py_crc8, METH_VARARGS, "crc8(frame_id, data): CRC-8/SAE-J1850 over the id (2 bytes LE) and data[:7]"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_wire_native", "The per-step wire codecs in C (hil/wire_native.py).", -1,
    module_methods, NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC PyInit__wire_native(void)
{
    crc8_init();
    if (intern_frame_names() < 0)
        return NULL;
    if (PyType_Ready(&FrameLayoutType) < 0 || PyType_Ready(&MessageWireType) < 0)
        return NULL;
    PyObject *structmod = PyImport_ImportModule("struct");
    if (!structmod)
        return NULL;
    struct_error = PyObject_GetAttrString(structmod, "error");
    Py_DECREF(structmod);
    if (!struct_error)
        return NULL;
    PyObject *m = PyModule_Create(&module_def);
    if (!m)
        return NULL;
    Py_INCREF(&FrameLayoutType);
    Py_INCREF(&MessageWireType);
    if (PyModule_AddObject(m, "FrameLayout", (PyObject *)&FrameLayoutType) < 0
        || PyModule_AddObject(m, "MessageWire", (PyObject *)&MessageWireType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
