// Pinocchio's ABA, RNEA and gravity for compiled code: hil_jit/pinocchio.py builds this on
// first use (g++, against the installed pin wheel's headers and libpinocchio_default.so) and
// numba kernels call hil_aba, hil_rnea, hil_gravity through their addresses
// (plant_server/kernels.py: substep_shim; controller_target/kernels.py: law_dynamics).
//
// With PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION the headers declare the library's explicit
// instantiations extern: rnea and computeGeneralizedGravity below are the library's
// exported functions, the ones the Python bindings call; aba resolves to the library's
// instantiation too, while the bindings carry their own copy of it, compiled from the same
// source (pin 4.1). hil_jit/pinocchio.py checks all three against the bindings, bit for
// bit, before using them (hil_tests/test_pinocchio_shim.py: whole sessions). Any C++
// exception fills the output with NaN (the firmware's checks and the plant's divergence
// check then stop the loop) instead of unwinding into numba's code.
#include <Python.h>
#include <boost/python.hpp>
#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <cstring>
#include <limits>

namespace bp = boost::python;
typedef Eigen::Ref<const Eigen::VectorXd> ConstRef;

struct Handle {
  const pinocchio::Model* model;   // the Python object's model: the caller keeps it alive
  pinocchio::Data* data;           // private to the handle
  int nv;
};

static void fill_nan(double* out, int n) {
  for (int j = 0; j < n; ++j) out[j] = std::numeric_limits<double>::quiet_NaN();
}

extern "C" void hil_aba(Handle* h, const double* q, const double* v, const double* tau,
                        double* out) {
  try {
    Eigen::Map<const Eigen::VectorXd> mq(q, h->nv), mv(v, h->nv), mt(tau, h->nv);
    ConstRef rq(mq), rv(mv), rt(mt);
    const Eigen::VectorXd& a =
        pinocchio::aba(*h->model, *h->data, rq, rv, rt, pinocchio::Convention::LOCAL);
    std::memcpy(out, a.data(), sizeof(double) * h->nv);
  } catch (...) {
    fill_nan(out, h->nv);
  }
}

extern "C" void hil_rnea(Handle* h, const double* q, const double* v, const double* a,
                         double* out) {
  try {
    Eigen::Map<const Eigen::VectorXd> mq(q, h->nv), mv(v, h->nv), ma(a, h->nv);
    ConstRef rq(mq), rv(mv), ra(ma);
    const Eigen::VectorXd& tau = pinocchio::rnea(*h->model, *h->data, rq, rv, ra);
    std::memcpy(out, tau.data(), sizeof(double) * h->nv);
  } catch (...) {
    fill_nan(out, h->nv);
  }
}

extern "C" void hil_gravity(Handle* h, const double* q, double* out) {
  try {
    Eigen::Map<const Eigen::VectorXd> mq(q, h->nv);
    ConstRef rq(mq);
    const Eigen::VectorXd& g = pinocchio::computeGeneralizedGravity(*h->model, *h->data, rq);
    std::memcpy(out, g.data(), sizeof(double) * h->nv);
  } catch (...) {
    fill_nan(out, h->nv);
  }
}

static PyObject* make(PyObject*, PyObject* arg) {
  try {
    bp::object o(bp::handle<>(bp::borrowed(arg)));
    bp::extract<const pinocchio::Model&> e(o);
    if (!e.check()) {
      PyErr_SetString(PyExc_TypeError, "expected a pinocchio.Model");
      return nullptr;
    }
    const pinocchio::Model& m = e();
    Handle* h = new Handle{&m, new pinocchio::Data(m), static_cast<int>(m.nv)};
    return PyLong_FromVoidPtr(h);
  } catch (const std::exception& exc) {
    PyErr_SetString(PyExc_RuntimeError, exc.what());
    return nullptr;
  }
}

static PyObject* release(PyObject*, PyObject* arg) {
  Handle* h = static_cast<Handle*>(PyLong_AsVoidPtr(arg));
  if (h == nullptr && PyErr_Occurred()) return nullptr;
  if (h != nullptr) {
    delete h->data;
    delete h;
  }
  Py_RETURN_NONE;
}

static PyObject* addresses(PyObject*, PyObject*) {
  return Py_BuildValue("(NNN)", PyLong_FromVoidPtr(reinterpret_cast<void*>(&hil_aba)),
                       PyLong_FromVoidPtr(reinterpret_cast<void*>(&hil_rnea)),
                       PyLong_FromVoidPtr(reinterpret_cast<void*>(&hil_gravity)));
}

static PyMethodDef methods[] = {
    {"make", make, METH_O, "make(model) -> handle: a private Data for the model (an int)"},
    {"release", release, METH_O, "release(handle): free what make allocated"},
    {"addresses", addresses, METH_NOARGS,
     "the addresses of hil_aba(h, q, v, tau, out), hil_rnea(h, q, v, a, out), "
     "hil_gravity(h, q, out)"},
    {nullptr, nullptr, 0, nullptr}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "hil_pinocchio_shim", nullptr, -1,
                                    methods};

PyMODINIT_FUNC PyInit_hil_pinocchio_shim(void) { return PyModule_Create(&module); }
