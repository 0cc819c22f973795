/* hil._node_native: the controller node's step on a received frame, in C (see hil/node_native.py).
 *
 * StepCore.on_message(msg, pose_for) is ControllerNode._on_message_py (hil/node.py: the frame
 * decoded, then on_frame, sync_time and step_at) for a step's ordinary frames, on the node's own
 * attributes (the node stays the one place its state is kept): a WheelFeedback is held as it
 * came (decoded when its Sync takes it, by the codec's own decode_values); a Sync of a later step
 * than the last, at a later or equal time, is answered. Everything else (a Sync of step 0, a
 * repeat, one from the past, a clock wrap, the first Sync, a held feedback decoded in Python)
 * is handed, untouched, to the Python twin (fallback). The callbacks are the node's: pose_for,
 * wheel_to_body, the controller's step and state, the codec's torque_command, on_state_change.
 * The only arithmetic here is the node's own on doubles (t = us / 1e6, ages, the stale test),
 * the same IEEE operations in the same order.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

static PyObject *s_arbitration_id, *s_is_extended_id, *s_data, *s_pending_fb, *s_last_answer, *s_last_step,
    *s_wraps, *s_last_us, *s_stepped, *s_state, *s_t, *s_health, *s_last_fb, *s_bad_feedback, *s_last_pose,
    *s_feedback_age, *s_pose_age, *s_stale, *s_was_stale, *s_on_state_change, *s_controller, *s_r, *s_d,
    *s_x, *s_y, *s_psi, *s_step, *s_codec, *s_torque_command, *s_armed, *s_fault, *s_kwnames,
    *s_msg_stale, *s_msg_fresh, *s_stale_after, *s_state_fn, *s_line_keys, *s_line_fields, *s_line_at, *one;

typedef struct {
    PyObject_HEAD
    PyObject *node;
    PyObject *fallback;       /* node._on_message_py */
    PyObject *state_fallback; /* node._state_values_py */
    PyObject *fb_decode;      /* the WheelFeedback layout's decode_values */
    PyObject *wheel_to_body;
    PyObject *decoded_type;   /* hil.frames.Decoded: a held feedback of that type goes to Python */
    long sync_id, feedback_id, sync_len, feedback_len, counter_modulo;
    int step_shift, step_bits, us_shift, us_bits;
    Py_ssize_t i_omega_l, i_omega_r, i_counter;
} StepCore;

static int core_traverse(StepCore *self, visitproc visit, void *arg)
{
    Py_VISIT(self->node); Py_VISIT(self->fallback); Py_VISIT(self->state_fallback); Py_VISIT(self->fb_decode);
    Py_VISIT(self->wheel_to_body); Py_VISIT(self->decoded_type);
    return 0;
}

static int core_clear(StepCore *self)
{
    Py_CLEAR(self->node); Py_CLEAR(self->fallback); Py_CLEAR(self->state_fallback); Py_CLEAR(self->fb_decode);
    Py_CLEAR(self->wheel_to_body); Py_CLEAR(self->decoded_type);
    return 0;
}

static void core_dealloc(StepCore *self)
{
    PyObject_GC_UnTrack(self);
    core_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* StepCore(node, fallback, state_fallback, fb_decode, wheel_to_body, decoded_type, sync_id, feedback_id, sync_len,
 *          feedback_len, counter_modulo, (step_shift, step_bits), (us_shift, us_bits),
 *          (i_omega_L, i_omega_R, i_counter)) */
static int core_init(StepCore *self, PyObject *args, PyObject *kwds)
{
    PyObject *node, *fallback, *state_fallback, *fb_decode, *w2b, *dtype;
    if (!PyArg_ParseTuple(args, "OOOOOOlllll(ii)(ii)(nnn)", &node, &fallback, &state_fallback, &fb_decode, &w2b, &dtype,
                          &self->sync_id, &self->feedback_id, &self->sync_len, &self->feedback_len,
                          &self->counter_modulo, &self->step_shift, &self->step_bits, &self->us_shift,
                          &self->us_bits, &self->i_omega_l, &self->i_omega_r, &self->i_counter))
        return -1;
    if (kwds && PyDict_GET_SIZE(kwds)) {
        PyErr_SetString(PyExc_TypeError, "StepCore takes no keyword arguments");
        return -1;
    }
    if (self->sync_len != 8 || self->feedback_len != 8 || self->counter_modulo <= 0
        || self->step_shift < 0 || self->us_shift < 0 || self->step_bits <= 0 || self->us_bits <= 0
        || self->step_shift + self->step_bits > 64 || self->us_shift + self->us_bits > 64
        || self->step_bits > 32 || self->us_bits != 32) {
        PyErr_SetString(PyExc_ValueError, "StepCore: a Sync layout or frame length it does not code");
        return -1;
    }
    Py_INCREF(node); Py_XSETREF(self->node, node);
    Py_INCREF(fallback); Py_XSETREF(self->fallback, fallback);
    Py_INCREF(state_fallback); Py_XSETREF(self->state_fallback, state_fallback);
    Py_INCREF(fb_decode); Py_XSETREF(self->fb_decode, fb_decode);
    Py_INCREF(w2b); Py_XSETREF(self->wheel_to_body, w2b);
    Py_INCREF(dtype); Py_XSETREF(self->decoded_type, dtype);
    return 0;
}

static PyObject *call_fallback(StepCore *self, PyObject *msg, PyObject *pose_for)
{
    PyObject *args[2] = {msg, pose_for};
    return PyObject_Vectorcall(self->fallback, args, 2, NULL);
}

/* the 8 data bytes of msg as an integer (little endian), or -1 (not 8 bytes: not a frame the codec decodes) */
static int data_raw(PyObject *msg, uint64_t *raw, PyObject **data_out)
{
    PyObject *data = PyObject_GetAttr(msg, s_data);
    if (!data)
        return -2;
    Py_buffer b;
    if (PyObject_GetBuffer(data, &b, PyBUF_SIMPLE) < 0) {
        Py_DECREF(data);
        return -2;
    }
    int rc = -1;
    if (b.len == 8) {
        const uint8_t *p = b.buf;
        uint64_t r = 0;
        for (int i = 7; i >= 0; i--)
            r = (r << 8) | p[i];
        *raw = r;
        rc = 0;
    }
    PyBuffer_Release(&b);
    if (data_out)
        *data_out = data;
    else
        Py_DECREF(data);
    return rc;
}

static int set_steal(PyObject *obj, PyObject *name, PyObject *value)
{
    if (!value)
        return -1;
    int rc = PyObject_SetAttr(obj, name, value);
    Py_DECREF(value);
    return rc;
}

/* a Python int attribute as long long; 1 if it is one (no overflow), 0 if None or not an int, -1 error */
static int attr_ll(PyObject *obj, PyObject *name, long long *out)
{
    PyObject *v = PyObject_GetAttr(obj, name);
    if (!v)
        return -1;
    int rc = 0;
    if (PyLong_CheckExact(v)) {
        int overflow;
        *out = PyLong_AsLongLongAndOverflow(v, &overflow);
        if (*out == -1 && PyErr_Occurred())
            rc = -1;
        else
            rc = overflow ? 0 : 1;
    }
    Py_DECREF(v);
    return rc;
}

static PyObject *torque(PyObject *node, double tau_l_d, PyObject *tau_l, PyObject *tau_r, int enable, long long step,
                        int fault)
{
    PyObject *codec = PyObject_GetAttr(node, s_codec);
    if (!codec)
        return NULL;
    PyObject *k = PyLong_FromLongLong(step);
    PyObject *zero = NULL;
    if (!tau_l) {  /* torque_command(0.0, 0.0, ...) */
        zero = PyFloat_FromDouble(tau_l_d);
        tau_l = tau_r = zero;
    }
    PyObject *res = NULL;
    if (k && tau_l) {
        PyObject *args[6] = {codec, tau_l, tau_r, enable ? Py_True : Py_False, k, fault ? Py_True : Py_False};
        res = PyObject_VectorcallMethod(s_torque_command, args, 3 | PY_VECTORCALL_ARGUMENTS_OFFSET, s_kwnames);
    }
    Py_XDECREF(zero);
    Py_XDECREF(k);
    Py_DECREF(codec);
    return res;
}

static PyObject *core_on_message(StepCore *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "on_message(msg, pose_for)");
        return NULL;
    }
    PyObject *msg = args[0], *pose_for = args[1], *node = self->node;
    PyObject *v = PyObject_GetAttr(msg, s_is_extended_id);
    if (!v)
        return NULL;
    int ext = PyObject_IsTrue(v);
    Py_DECREF(v);
    if (ext < 0)
        return NULL;
    if (ext)  /* the DBC's ids are 11-bit: another frame */
        Py_RETURN_NONE;
    v = PyObject_GetAttr(msg, s_arbitration_id);
    if (!v)
        return NULL;
    long arb = PyLong_Check(v) ? PyLong_AsLong(v) : -2;
    Py_DECREF(v);
    if (arb == -1 && PyErr_Occurred())
        return NULL;
    if (arb == -2)
        return call_fallback(self, msg, pose_for);
    uint64_t raw;
    if (arb == self->feedback_id) {  /* held as it came: decoded when its Sync takes it */
        int rc = data_raw(msg, &raw, NULL);
        if (rc == -2)
            return NULL;
        if (rc == 0 && PyObject_SetAttr(node, s_pending_fb, msg) < 0)
            return NULL;
        Py_RETURN_NONE;
    }
    if (arb != self->sync_id)
        Py_RETURN_NONE;
    int rc = data_raw(msg, &raw, NULL);
    if (rc == -2)
        return NULL;
    if (rc < 0)  /* a short Sync: not decoded, not taken */
        Py_RETURN_NONE;
    long long k = (long long)((raw >> self->step_shift) & ((self->step_bits == 64) ? ~0ULL : ((1ULL << self->step_bits) - 1)));
    long long us32 = (long long)((raw >> self->us_shift) & 0xFFFFFFFFULL);

    /* the cases the Python twin takes, before anything is changed */
    if (k == 0)
        return call_fallback(self, msg, pose_for);
    PyObject *last = PyObject_GetAttr(node, s_last_answer);
    if (!last)
        return NULL;
    int repeat_step = 0;
    if (last != Py_None) {
        if (!PyTuple_CheckExact(last) || PyTuple_GET_SIZE(last) != 3) {
            repeat_step = 1;
        } else {
            long long ls = PyLong_AsLongLong(PyTuple_GET_ITEM(last, 0));
            if (ls == -1 && PyErr_Occurred())
                PyErr_Clear(), repeat_step = 1;
            else
                repeat_step = ls == k;
        }
    }
    Py_DECREF(last);
    if (repeat_step)
        return call_fallback(self, msg, pose_for);
    long long last_step, wraps, last_us;
    int a = attr_ll(node, s_last_step, &last_step);
    if (a < 0)
        return NULL;
    int b = a ? attr_ll(node, s_wraps, &wraps) : 0;
    if (b < 0)
        return NULL;
    int c = b ? attr_ll(node, s_last_us, &last_us) : 0;
    if (c < 0)
        return NULL;
    if (!c || wraps < 0 || wraps > (1LL << 20) || k <= last_step)
        return call_fallback(self, msg, pose_for);
    long long us = us32 + (wraps << 32);
    if (us < last_us)  /* a wrap of the clock, or a Sync from the past */
        return call_fallback(self, msg, pose_for);
    PyObject *fb = PyObject_GetAttr(node, s_pending_fb);
    if (!fb)
        return NULL;
    if (fb != Py_None && PyObject_TypeCheck(fb, (PyTypeObject *)self->decoded_type)) {
        Py_DECREF(fb);
        return call_fallback(self, msg, pose_for);
    }

    /* on_frame */
    PyObject *ret = NULL, *fbv = NULL, *pose = NULL, *health = NULL, *lastfb = NULL, *lastpose = NULL;
    PyObject *tau = NULL, *state = NULL, *cmd = NULL, *tmp;
    int crc_ok = 0;
    if (PyObject_SetAttr(node, s_pending_fb, Py_None) < 0)
        goto done;
    /* sync_time: the clock taken (wraps unchanged) */
    if (set_steal(node, s_last_us, PyLong_FromLongLong(us)) < 0 || set_steal(node, s_last_step, PyLong_FromLongLong(k)) < 0)
        goto done;
    double t = (double)us / 1e6;
    if (fb != Py_None) {  /* the held feedback, decoded as FrameCodec.decode would */
        PyObject *data = PyObject_GetAttr(fb, s_data);
        if (!data)
            goto done;
        fbv = PyObject_CallOneArg(self->fb_decode, data);
        Py_DECREF(data);
        if (!fbv)
            goto done;
        if (!PyTuple_CheckExact(fbv) || PyTuple_GET_SIZE(fbv) != 2) {
            PyErr_SetString(PyExc_TypeError, "StepCore: decode_values gave no (values, crc_ok)");
            goto done;
        }
        PyObject *counter = PyTuple_GET_ITEM(PyTuple_GET_ITEM(fbv, 0), self->i_counter);
        long long cnt = PyLong_AsLongLong(counter);
        if (cnt == -1 && PyErr_Occurred())
            goto done;
        long long m = self->counter_modulo;
        if (cnt != ((k % m) + m) % m)
            Py_CLEAR(fbv);  /* stale: not used */
        else if ((crc_ok = PyObject_IsTrue(PyTuple_GET_ITEM(fbv, 1))) < 0)
            goto done;
    }
    tmp = PyFloat_FromDouble(t);
    if (!tmp)
        goto done;
    pose = PyObject_CallOneArg(pose_for, tmp);
    Py_DECREF(tmp);
    if (!pose)
        goto done;
    /* step_at (step != 0: no new run) */
    if (PyObject_SetAttr(node, s_stepped, Py_True) < 0 || PyObject_SetAttr(node, s_state, Py_None) < 0
        || set_steal(node, s_t, PyFloat_FromDouble(t)) < 0)
        goto done;
    if (!(health = PyObject_GetAttr(node, s_health)))
        goto done;
    if (fbv && crc_ok) {
        PyObject *vals = PyTuple_GET_ITEM(fbv, 0);
        PyObject *wl = PyNumber_Float(PyTuple_GET_ITEM(vals, self->i_omega_l));
        PyObject *wr = wl ? PyNumber_Float(PyTuple_GET_ITEM(vals, self->i_omega_r)) : NULL;
        PyObject *tt = wr ? PyFloat_FromDouble(t) : NULL;
        if (!tt) {
            Py_XDECREF(wl); Py_XDECREF(wr);
            goto done;
        }
        if (set_steal(node, s_last_fb, PyTuple_Pack(3, tt, wl, wr)) < 0) {
            Py_DECREF(tt); Py_DECREF(wl); Py_DECREF(wr);
            goto done;
        }
        Py_DECREF(tt); Py_DECREF(wl); Py_DECREF(wr);
    } else if (fbv) {
        PyObject *n = PyObject_GetAttr(health, s_bad_feedback);
        if (!n)
            goto done;
        PyObject *n1 = PyNumber_Add(n, one);
        Py_DECREF(n);
        if (set_steal(health, s_bad_feedback, n1) < 0)
            goto done;
    }
    if (pose != Py_None && PyObject_SetAttr(node, s_last_pose, pose) < 0)
        goto done;
    if (!(lastfb = PyObject_GetAttr(node, s_last_fb)) || !(lastpose = PyObject_GetAttr(node, s_last_pose)))
        goto done;
    int have_fb = PyObject_IsTrue(lastfb), have_pose = PyObject_IsTrue(lastpose);
    if (have_fb < 0 || have_pose < 0)
        goto done;
    double fa = INFINITY, pa = INFINITY;
    if (have_fb) {
        PyObject *t0 = PySequence_GetItem(lastfb, 0);
        double d = t0 ? PyFloat_AsDouble(t0) : -1.0;
        Py_XDECREF(t0);
        if (!t0 || (d == -1.0 && PyErr_Occurred()))
            goto done;
        fa = t - d;
    }
    if (have_pose) {
        PyObject *t0 = PyObject_GetAttr(lastpose, s_t);
        double d = t0 ? PyFloat_AsDouble(t0) : -1.0;
        Py_XDECREF(t0);
        if (!t0 || (d == -1.0 && PyErr_Occurred()))
            goto done;
        pa = t - d;
    }
    if (set_steal(health, s_feedback_age, PyFloat_FromDouble(fa)) < 0
        || set_steal(health, s_pose_age, PyFloat_FromDouble(pa)) < 0)
        goto done;
    PyObject *sa = PyObject_GetAttr(node, s_stale_after);  /* the node's, read as step_at reads it */
    double stale_after = sa ? PyFloat_AsDouble(sa) : -1.0;
    Py_XDECREF(sa);
    if (!sa || (stale_after == -1.0 && PyErr_Occurred()))
        goto done;
    double bound = stale_after + 1e-12;
    int stale = fa > bound || pa > bound;
    if (PyObject_SetAttr(health, s_stale, stale ? Py_True : Py_False) < 0)
        goto done;
    PyObject *was = PyObject_GetAttr(node, s_was_stale);
    if (!was)
        goto done;
    int changed = PyObject_RichCompareBool(stale ? Py_True : Py_False, was, Py_NE);
    Py_DECREF(was);
    if (changed < 0)
        goto done;
    if (changed) {
        PyObject *cb = PyObject_GetAttr(node, s_on_state_change);
        if (!cb)
            goto done;
        int truthy = PyObject_IsTrue(cb);
        PyObject *r = truthy > 0 ? PyObject_CallOneArg(cb, stale ? s_msg_stale : s_msg_fresh) : NULL;
        Py_DECREF(cb);
        if (truthy < 0 || (truthy > 0 && !r))
            goto done;
        Py_XDECREF(r);
    }
    if (PyObject_SetAttr(node, s_was_stale, stale ? Py_True : Py_False) < 0)
        goto done;
    if (lastfb == Py_None || lastpose == Py_None) {
        cmd = torque(node, 0.0, NULL, NULL, 0, k, 1);
    } else {
        PyObject *r = PyObject_GetAttr(node, s_r), *d = r ? PyObject_GetAttr(node, s_d) : NULL;
        PyObject *w1 = d ? PySequence_GetItem(lastfb, 1) : NULL, *w2 = w1 ? PySequence_GetItem(lastfb, 2) : NULL;
        PyObject *vw = NULL;
        if (w2) {
            PyObject *wargs[4] = {w1, w2, r, d};
            vw = PyObject_Vectorcall(self->wheel_to_body, wargs, 4, NULL);
        }
        Py_XDECREF(r); Py_XDECREF(d); Py_XDECREF(w1); Py_XDECREF(w2);
        if (!vw)
            goto done;
        PyObject *x = PyObject_GetAttr(lastpose, s_x), *y = x ? PyObject_GetAttr(lastpose, s_y) : NULL;
        PyObject *psi = y ? PyObject_GetAttr(lastpose, s_psi) : NULL;
        PyObject *xyp = psi ? PyTuple_Pack(3, x, y, psi) : NULL;
        Py_XDECREF(x); Py_XDECREF(y); Py_XDECREF(psi);
        PyObject *vwt = NULL;
        if (xyp) {  /* (v, w) as a tuple, as `v, w = wheel_to_body(...)` unpacks then packs it */
            PyObject *seq = PySequence_Fast(vw, "cannot unpack non-iterable wheel_to_body result");
            if (seq && PySequence_Fast_GET_SIZE(seq) == 2)
                vwt = PyTuple_Pack(2, PySequence_Fast_GET_ITEM(seq, 0), PySequence_Fast_GET_ITEM(seq, 1));
            else if (seq)
                PyErr_SetString(PyExc_ValueError, "wheel_to_body: not two values");
            Py_XDECREF(seq);
        }
        Py_DECREF(vw);
        PyObject *ctrl = vwt ? PyObject_GetAttr(node, s_controller) : NULL;
        PyObject *tt = ctrl ? PyFloat_FromDouble(t) : NULL;
        if (tt) {
            PyObject *sargs[4] = {ctrl, tt, xyp, vwt};
            tau = PyObject_VectorcallMethod(s_step, sargs, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        }
        Py_XDECREF(tt); Py_XDECREF(xyp); Py_XDECREF(vwt);
        if (!tau) {
            Py_XDECREF(ctrl);
            goto done;
        }
        PyObject *tseq = PySequence_Fast(tau, "cannot unpack non-iterable torques");
        if (!tseq || PySequence_Fast_GET_SIZE(tseq) != 2) {
            if (tseq)
                PyErr_SetString(PyExc_ValueError, "Controller.step: not two torques");
            Py_XDECREF(tseq);
            Py_DECREF(ctrl);
            goto done;
        }
        state = PyObject_CallMethodNoArgs(ctrl, s_state_fn);
        Py_DECREF(ctrl);
        if (!state || PyObject_SetAttr(node, s_state, state) < 0) {
            Py_DECREF(tseq);
            goto done;
        }
        int fault;
        if (PyDict_CheckExact(state)) {
            PyObject *f = PyDict_GetItemWithError(state, s_fault);  /* state.get("fault", 0) */
            fault = f ? PyObject_IsTrue(f) : (PyErr_Occurred() ? -1 : 0);
        } else {
            PyObject *zero = PyLong_FromLong(0);
            PyObject *f = zero ? PyObject_CallMethod(state, "get", "OO", s_fault, zero) : NULL;
            Py_XDECREF(zero);
            fault = f ? PyObject_IsTrue(f) : -1;
            Py_XDECREF(f);
        }
        if (fault < 0) {
            Py_DECREF(tseq);
            goto done;
        }
        fault = fault || stale;
        PyObject *armed = PyObject_GetAttr(node, s_armed);
        int arm = armed ? PyObject_IsTrue(armed) : -1;
        Py_XDECREF(armed);
        if (arm < 0) {
            Py_DECREF(tseq);
            goto done;
        }
        cmd = torque(node, 0.0, PySequence_Fast_GET_ITEM(tseq, 0), PySequence_Fast_GET_ITEM(tseq, 1),
                     arm && !fault, k, fault);
        Py_DECREF(tseq);
    }
    if (!cmd)
        goto done;
    /* on_frame: the answer kept for a repeat of this Sync */
    PyObject *kk = PyLong_FromLongLong(k), *uu = kk ? PyObject_GetAttr(node, s_last_us) : NULL;
    PyObject *ans = uu ? PyTuple_Pack(3, kk, uu, cmd) : NULL;
    Py_XDECREF(kk); Py_XDECREF(uu);
    if (set_steal(node, s_last_answer, ans) < 0)
        goto done;
    ret = cmd;
    cmd = NULL;
done:
    Py_XDECREF(fb); Py_XDECREF(fbv); Py_XDECREF(pose); Py_XDECREF(health); Py_XDECREF(lastfb);
    Py_XDECREF(lastpose); Py_XDECREF(tau); Py_XDECREF(state); Py_XDECREF(cmd);
    return ret;
}

/* state_values() -> (fields, values): ControllerNode._state_values_py for a state whose keys are the
 * last line's (the controller's state dict after a step), else that twin itself */
static PyObject *core_state_values(StepCore *self, PyObject *Py_UNUSED(ignored))
{
    PyObject *node = self->node, *state = NULL, *keys = NULL, *fields = NULL, *at = NULL, *values = NULL, *ret = NULL;
    int fallback = 1;
    if (!(state = PyObject_GetAttr(node, s_state)) || !(keys = PyObject_GetAttr(node, s_line_keys))
        || !(fields = PyObject_GetAttr(node, s_line_fields)) || !(at = PyObject_GetAttr(node, s_line_at)))
        goto done;
    if (!PyDict_CheckExact(state) || !PyTuple_CheckExact(keys) || !PyTuple_CheckExact(fields) || !PyTuple_CheckExact(at)
        || PyTuple_GET_SIZE(at) != 3 || PyDict_GET_SIZE(state) != PyTuple_GET_SIZE(keys)
        || PyTuple_GET_SIZE(fields) < PyTuple_GET_SIZE(keys))
        goto done;
    Py_ssize_t nf = PyTuple_GET_SIZE(fields), idx[3];
    for (int j = 0; j < 3; j++) {
        idx[j] = PyLong_CheckExact(PyTuple_GET_ITEM(at, j)) ? PyLong_AsSsize_t(PyTuple_GET_ITEM(at, j)) : -1;
        if (idx[j] == -1 && PyErr_Occurred())
            goto done;
        if (idx[j] < 0 || idx[j] >= nf)
            goto done;
    }
    Py_ssize_t pos = 0, i = 0;
    PyObject *k, *v;
    while (PyDict_Next(state, &pos, &k, &v)) {  /* tuple(state) == node._line_keys */
        PyObject *want = PyTuple_GET_ITEM(keys, i++);
        int eq = k == want ? 1 : PyObject_RichCompareBool(k, want, Py_EQ);
        if (eq < 0)
            goto done;
        if (!eq)
            goto done;
    }
    fallback = 0;
    if (!(values = PyList_New(nf)))
        goto done;
    pos = 0, i = 0;
    while (PyDict_Next(state, &pos, &k, &v)) {  /* list(map(float, state.values())) */
        PyObject *f = PyNumber_Float(v);
        if (!f)
            goto done;
        PyList_SET_ITEM(values, i++, f);
    }
    for (; i < nf; i++)
        PyList_SET_ITEM(values, i, Py_NewRef(Py_None));
    PyObject *t = PyObject_GetAttr(node, s_t);
    if (!t)
        goto done;
    PyList_SetItem(values, idx[0], t);  /* steals t */
    PyObject *armed = PyObject_GetAttr(node, s_armed);
    PyObject *ia = armed ? PyNumber_Long(armed) : NULL;
    Py_XDECREF(armed);
    if (!ia)
        goto done;
    PyList_SetItem(values, idx[1], ia);
    PyObject *health = PyObject_GetAttr(node, s_health);
    PyObject *st = health ? PyObject_GetAttr(health, s_stale) : NULL;
    Py_XDECREF(health);
    PyObject *is = st ? PyNumber_Long(st) : NULL;
    Py_XDECREF(st);
    if (!is)
        goto done;
    PyList_SetItem(values, idx[2], is);
    ret = PyTuple_Pack(2, fields, values);
done:
    Py_XDECREF(state); Py_XDECREF(keys); Py_XDECREF(fields); Py_XDECREF(at); Py_XDECREF(values);
    if (fallback && !PyErr_Occurred())
        return PyObject_CallNoArgs(self->state_fallback);
    return ret;
}

static PyMethodDef core_methods[] = {
    {"state_values", (PyCFunction)core_state_values, METH_NOARGS,
     "state_values() -> (fields, values) (ControllerNode._state_values_py)"},
    {"on_message", (PyCFunction)(void (*)(void))core_on_message, METH_FASTCALL,
     "on_message(msg, pose_for) -> the TorqueCommand answering a Sync, else None (ControllerNode._on_message_py)"},
    {NULL, NULL, 0, NULL}
};

static PyTypeObject StepCoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hil._node_native.StepCore",
    .tp_basicsize = sizeof(StepCore),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "A ControllerNode's step on received frames (hil/node_native.c)",
    .tp_traverse = (traverseproc)core_traverse,
    .tp_clear = (inquiry)core_clear,
    .tp_dealloc = (destructor)core_dealloc,
    .tp_init = (initproc)core_init,
    .tp_new = PyType_GenericNew,
    .tp_methods = core_methods,
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_node_native", "The controller node's step in C (hil/node_native.py).", -1,
    NULL, NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC PyInit__node_native(void)
{
#define INTERN(v, s) if (!(v = PyUnicode_InternFromString(s))) return NULL
    INTERN(s_arbitration_id, "arbitration_id"); INTERN(s_is_extended_id, "is_extended_id"); INTERN(s_data, "data");
    INTERN(s_pending_fb, "_pending_fb"); INTERN(s_last_answer, "_last_answer"); INTERN(s_last_step, "_last_step");
    INTERN(s_wraps, "_wraps"); INTERN(s_last_us, "_last_us"); INTERN(s_stepped, "_stepped");
    INTERN(s_state, "_state"); INTERN(s_t, "t"); INTERN(s_health, "health"); INTERN(s_last_fb, "_last_fb");
    INTERN(s_bad_feedback, "bad_feedback"); INTERN(s_last_pose, "_last_pose"); INTERN(s_feedback_age, "feedback_age");
    INTERN(s_pose_age, "pose_age"); INTERN(s_stale, "stale"); INTERN(s_was_stale, "_was_stale");
    INTERN(s_on_state_change, "_on_state_change"); INTERN(s_controller, "controller"); INTERN(s_r, "r");
    INTERN(s_d, "d"); INTERN(s_x, "x"); INTERN(s_y, "y"); INTERN(s_psi, "psi"); INTERN(s_step, "step");
    INTERN(s_codec, "codec"); INTERN(s_torque_command, "torque_command"); INTERN(s_armed, "armed");
    INTERN(s_fault, "fault"); INTERN(s_msg_stale, "stale inputs: torque disabled");
    INTERN(s_msg_fresh, "inputs fresh again"); INTERN(s_stale_after, "stale_after"); INTERN(s_state_fn, "state");
    INTERN(s_line_keys, "_line_keys"); INTERN(s_line_fields, "_line_fields"); INTERN(s_line_at, "_line_at");
    if (!(one = PyLong_FromLong(1)))
        return NULL;
#undef INTERN
    if (!(s_kwnames = Py_BuildValue("(sss)", "enable", "step", "ctrl_fault")))
        return NULL;
    if (PyType_Ready(&StepCoreType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module_def);
    if (!m)
        return NULL;
    Py_INCREF(&StepCoreType);
    if (PyModule_AddObject(m, "StepCore", (PyObject *)&StepCoreType) < 0) {
        Py_DECREF(&StepCoreType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
