/* plant_fmu._fmi_native: the Plant's per-step FMI 2 calls in one C call (see fmi_native.py).
 *
 * Stepper(set_real, do_step, get_real, component, input_vrs, output_vrs, make): the addresses
 * of fmi2SetReal, fmi2DoStep and fmi2GetReal as fmpy resolved them (the same library the
 * Python path calls through ctypes), the instance, the value references and the output
 * constructor (PlantOutputs) and, optionally, its field names: then the outputs object is made
 * as its frozen dataclass __init__ makes it (object.__new__, then object.__setattr__ of each
 * field; plant.py passes them only for a class whose __init__ does nothing else), without the
 * Python call. step(t, h, *inputs) sets the inputs, steps [t, t + h] and
 * returns make(t + h, *outputs); on an FMI status > fmi2Warning it returns the stage that
 * failed (1 setReal, 2 doStep, 3 getReal) and plant.py raises as its Python path does.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>

typedef unsigned int fmi2ValueReference;
typedef int (*fmi2SetRealT)(void *, const fmi2ValueReference *, size_t, const double *);
typedef int (*fmi2GetRealT)(void *, const fmi2ValueReference *, size_t, double *);
typedef int (*fmi2DoStepT)(void *, double, double, int);

#define MAX_VARS 64

typedef struct {
    PyObject_HEAD
    fmi2SetRealT set_real;
    fmi2DoStepT do_step;
    fmi2GetRealT get_real;
    void *component;
    size_t nu, ny;
    fmi2ValueReference u_vr[MAX_VARS], y_vr[MAX_VARS];
    PyObject *make;
    PyObject *fields; /* tuple of interned field names, or NULL: call make */
} Stepper;

static void stepper_dealloc(Stepper *self)
{
    Py_XDECREF(self->make);
    Py_XDECREF(self->fields);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int vrs(PyObject *seq, fmi2ValueReference *out, size_t *n)
{
    PyObject *f = PySequence_Fast(seq, "Stepper: value references must be a sequence");
    if (!f)
        return -1;
    Py_ssize_t len = PySequence_Fast_GET_SIZE(f);
    if (len < 1 || len > MAX_VARS) {
        Py_DECREF(f);
        PyErr_Format(PyExc_ValueError, "Stepper: %zd value references (1..%d)", len, MAX_VARS);
        return -1;
    }
    for (Py_ssize_t i = 0; i < len; i++) {
        unsigned long v = PyLong_AsUnsignedLong(PySequence_Fast_GET_ITEM(f, i));
        if (v == (unsigned long)-1 && PyErr_Occurred()) {
            Py_DECREF(f);
            return -1;
        }
        out[i] = (fmi2ValueReference)v;
    }
    *n = (size_t)len;
    Py_DECREF(f);
    return 0;
}

static int stepper_init(Stepper *self, PyObject *args, PyObject *kw)
{
    unsigned long long set_real, do_step, get_real, component;
    PyObject *u, *y, *make, *fields = Py_None;
    (void)kw;
    if (!PyArg_ParseTuple(args, "KKKKOOO|O", &set_real, &do_step, &get_real, &component, &u, &y, &make, &fields))
        return -1;
    if (!set_real || !do_step || !get_real || !component || !PyCallable_Check(make)) {
        PyErr_SetString(PyExc_ValueError, "Stepper: a null function or instance, or make not callable");
        return -1;
    }
    if (vrs(u, self->u_vr, &self->nu) < 0 || vrs(y, self->y_vr, &self->ny) < 0)
        return -1;
    self->set_real = (fmi2SetRealT)(uintptr_t)set_real;
    self->do_step = (fmi2DoStepT)(uintptr_t)do_step;
    self->get_real = (fmi2GetRealT)(uintptr_t)get_real;
    self->component = (void *)(uintptr_t)component;
    Py_XSETREF(self->make, Py_NewRef(make));
    Py_CLEAR(self->fields);
    if (fields != Py_None) {
        if (!PyType_Check(make) || !PyTuple_Check(fields) || (size_t)PyTuple_GET_SIZE(fields) != 1 + self->ny) {
            PyErr_SetString(PyExc_ValueError, "Stepper: fields must be a tuple of 1 + outputs names of a class");
            return -1;
        }
        for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(fields); i++)
            if (!PyUnicode_Check(PyTuple_GET_ITEM(fields, i))) {
                PyErr_SetString(PyExc_TypeError, "Stepper: field names must be str");
                return -1;
            }
        self->fields = Py_NewRef(fields);
    }
    return 0;
}

/* step(t, h, *inputs) -> make(t + h, *outputs), or the failed stage (1, 2, 3) as an int */
static PyObject *stepper_step(Stepper *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (!self->make) {
        PyErr_SetString(PyExc_RuntimeError, "the plant is closed");
        return NULL;
    }
    if ((size_t)nargs != 2 + self->nu) {
        PyErr_Format(PyExc_TypeError, "step(t, h, %zu inputs), got %zd arguments", self->nu, nargs);
        return NULL;
    }
    double t = PyFloat_AsDouble(args[0]), h = PyFloat_AsDouble(args[1]);
    if ((t == -1.0 || h == -1.0) && PyErr_Occurred())
        return NULL;
    double u[MAX_VARS], y[MAX_VARS];
    for (size_t i = 0; i < self->nu; i++) {
        PyObject *v = args[2 + i];
        /* as a ctypes c_double array item takes it: a float, or anything with __float__ */
        u[i] = PyFloat_Check(v) ? PyFloat_AS_DOUBLE(v) : PyFloat_AsDouble(v);
        if (u[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    if (self->set_real(self->component, self->u_vr, self->nu, u) > 1)
        return PyLong_FromLong(1);
    if (self->do_step(self->component, t, h, 1) > 1)
        return PyLong_FromLong(2);
    if (self->get_real(self->component, self->y_vr, self->ny, y) > 1)
        return PyLong_FromLong(3);
    PyObject *vals[1 + MAX_VARS];
    size_t n = 1 + self->ny, made = 0;
    PyObject *out = NULL;
    vals[made] = PyFloat_FromDouble(t + h);  /* Plant._t += h: the same double */
    while (vals[made] && ++made < n)
        vals[made] = PyFloat_FromDouble(y[made - 1]);
    if (made == n && self->fields) {  /* object.__new__(make), then object.__setattr__ per field */
        PyTypeObject *tp = (PyTypeObject *)self->make;
        PyObject *empty = PyTuple_New(0);
        out = empty ? tp->tp_new(tp, empty, NULL) : NULL;
        Py_XDECREF(empty);
        for (size_t i = 0; out && i < n; i++)
            if (PyObject_GenericSetAttr(out, PyTuple_GET_ITEM(self->fields, i), vals[i]) < 0)
                Py_CLEAR(out);
    } else if (made == n)
        out = PyObject_Vectorcall(self->make, vals, n, NULL);
    for (size_t i = 0; i < made; i++)
        Py_DECREF(vals[i]);
    return out;
}

/* close(): no more calls into the instance (it is about to be freed) */
static PyObject *stepper_close(Stepper *self, PyObject *unused)
{
    (void)unused;
    Py_CLEAR(self->make);
    Py_RETURN_NONE;
}

static PyMethodDef stepper_methods[] = {
    {"step", (PyCFunction)(void (*)(void))stepper_step, METH_FASTCALL,
     "step(t, h, *inputs) -> make(t + h, *outputs), or the failed stage 1/2/3 (setReal, doStep, getReal)"},
    {"close", (PyCFunction)stepper_close, METH_NOARGS, "close(): refuse every later step"},
    {NULL, NULL, 0, NULL}
};

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "plant_fmu._fmi_native.Stepper",
    .tp_basicsize = sizeof(Stepper),
    .tp_dealloc = (destructor)stepper_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Stepper(set_real, do_step, get_real, component, input_vrs, output_vrs, make)",
    .tp_methods = stepper_methods,
    .tp_init = (initproc)stepper_init,
    .tp_new = PyType_GenericNew,
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_fmi_native", "The Plant's per-step FMI 2 calls in C (plant_fmu/fmi_native.py).",
    -1, NULL, NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC PyInit__fmi_native(void)
{
    if (PyType_Ready(&StepperType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module_def);
    if (!m)
        return NULL;
    Py_INCREF(&StepperType);
    if (PyModule_AddObject(m, "Stepper", (PyObject *)&StepperType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
