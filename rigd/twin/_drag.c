/* Aerodynamic drag on the tether, run inside mj_step as MuJoCo's passive-force callback.
 *
 * Why C: for 5-30 links the per-call overhead of numpy dominates (a numpy drag costs ~20x
 * the bare step); here it costs a few percent. The callback is process-global in MuJoCo,
 * so all per-model data lives in the model itself: a custom numeric field "rigd_drag".
 * A model without that field is left untouched, so other models in the process are safe.
 *
 * Layout of rigd_drag (all doubles), version 2 (rigd_drag_layout; rigd checks it at install):
 *   [0] version (=2)  [1] record count n  [2] fade-in time (s, 0 = none)  [3..5] wind (m/s)
 *   then n records of RIGD_REC doubles:
 *   body id, kind, k_a, k_b, end offset along the body's local z (m), law, d/nu (s/m), 1 spare
 * kinds: 0 isotropic drag on the COM velocity, applied at the record's point on the link (ADAMS; its lower end or its COM, drag.applied_at);
 *        1 cross-flow: k_a on the normal component, k_b on the tangential one, at the COM;
 *        2 isotropic drag at the COM (sphere / drogue).
 * laws (k_a's coefficient against Re = speed * d/nu; speed: the normal one for kind 1):
 *        0 constant; 1 a cylinder, White's C = 1 + 10 Re^(-2/3); 2 a sphere, Schiller and
 *        Naumann's C = 24/Re (1 + 0.15 Re^0.687) up to Re 1000, 0.44 above. For 1 and 2 the
 *        k's "C" is a factor on the correlation. Written as force per speed, so both stay
 *        finite (and the force continuous) at rest, where C(Re) grows without bound.
 * The k's already include 1/2 rho C A. The callback adds the drag's generalized forces to
 * qfrc_passive itself, in O(bodies + dofs): each body's wrench is moved to its tree's
 * reference point (subtree_com of its root, where cdof and cvel live), summed over subtrees
 * from the leaves up, and each dof takes cdof . (its body's subtree sum). Written to
 * xfrc_applied instead, MuJoCo maps each body's wrench through a full Jacobian (mj_applyFT):
 * 15 us of a 57 us step at 36 links, 26 %, O(bodies x dofs). rigd_drag_xfrc writes the
 * same wrenches to xfrc_applied for what reads body forces (cfrc_int, the arm's load) and
 * for tests. Nothing here needs MuJoCo functions: only its struct layout.
 */
#include <math.h>
#include <string.h>
#include <Python.h>
#include <mujoco/mujoco.h>

#define RIGD_HDR 6
#define RIGD_REC 8

static int find_params(const mjModel* m) {
  for (int i = 0; i < m->nnumeric; i++) {
    if (strcmp(m->names + m->name_numericadr[i], "rigd_drag") == 0) return i;
  }
  return -1;
}

static double smoothstep(double x, double x1) {
  if (x1 <= 0 || x >= x1) return 1.0;
  if (x <= 0) return 0.0;
  double s = x / x1;
  return s * s * (3.0 - 2.0 * s);
}

#define RIGD_LAYOUT 2

int rigd_abi_version(void) { return mjVERSION_HEADER; }
int rigd_drag_layout(void) { return RIGD_LAYOUT; }
/* what the callback does with the forces: 1 (before this number existed) wrote them to
 * xfrc_applied; 2 adds them to qfrc_passive, and rigd_drag_xfrc gives the wrenches */
int rigd_drag_contract(void) { return 2; }

/* speed * C(Re): the drag force per k and per unit velocity, Re = speed * d_over_nu */
static double speed_times_c(double speed, int law, double d_over_nu) {
  if (law == 1) return speed + 10.0 * cbrt(speed) * pow(d_over_nu, -2.0 / 3.0);
  if (law == 2) {
    double re = speed * d_over_nu;
    if (re >= 1000.0) return 0.44 * speed;
    return 24.0 / d_over_nu * (1.0 + 0.15 * pow(re, 0.687));
  }
  return speed;
}

/* The drag parameters of a model rigd built, or NULL (another model: left alone). */
static const mjtNum* drag_params(const mjModel* m) {
  int id = find_params(m);
  if (id < 0) return NULL;
  const mjtNum* p = m->numeric_data + m->numeric_adr[id];
  /* version 1 (an MJCF exported by an older rigd) had zeros where law and d/nu now are: the
   * constant law, read the same way */
  if ((int)p[0] != RIGD_LAYOUT && (int)p[0] != 1) return NULL;
  return p;
}

/* Record r's wrench at its body's COM, faded in: force out[0..2], torque out[3..5]; the COM
 * relative to the root's subtree com in com[3]; returns the body id. */
static int record_wrench(const mjModel* m, const mjData* d, const mjtNum* p, int r, double fade,
                         double out[6], double com[3]) {
  const mjtNum* wind = p + 3;
  const mjtNum* rec = p + RIGD_HDR + RIGD_REC * r;
  int b = (int)rec[0];
  int kind = (int)rec[1];
  int law = (int)rec[5];
  const mjtNum* xi = d->xipos + 3 * b;
  const mjtNum* root = d->subtree_com + 3 * m->body_rootid[b];
  const mjtNum* w = d->cvel + 6 * b;      /* angular velocity */
  const mjtNum* vc = d->cvel + 6 * b + 3; /* linear velocity at the root's subtree com */
  double rx = xi[0] - root[0], ry = xi[1] - root[1], rz = xi[2] - root[2];
  com[0] = rx, com[1] = ry, com[2] = rz;
  /* COM velocity relative to the air */
  double v[3] = {vc[0] + w[1] * rz - w[2] * ry - wind[0],
                 vc[1] + w[2] * rx - w[0] * rz - wind[1],
                 vc[2] + w[0] * ry - w[1] * rx - wind[2]};
  double f[3], arm[3] = {0, 0, 0};
  if (kind == 1) {
    const mjtNum* R = d->xmat + 9 * b;    /* row-major: local z axis is column 2 */
    double t[3] = {R[2], R[5], R[8]};
    double vt = v[0] * t[0] + v[1] * t[1] + v[2] * t[2];
    double vn[3] = {v[0] - vt * t[0], v[1] - vt * t[1], v[2] - vt * t[2]};
    double sn = rec[2] * speed_times_c(sqrt(vn[0] * vn[0] + vn[1] * vn[1] + vn[2] * vn[2]), law, rec[6]);
    double st = rec[3] * fabs(vt);
    for (int k = 0; k < 3; k++) f[k] = -(sn * vn[k] + st * vt * t[k]);
  } else {
    double s = rec[2] * speed_times_c(sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]), law, rec[6]);
    for (int k = 0; k < 3; k++) f[k] = -s * v[k];
    if (kind == 0) {
      /* point of application: body origin + R * (0,0,offset), relative to the COM */
      const mjtNum* R = d->xmat + 9 * b;
      const mjtNum* x = d->xpos + 3 * b;
      for (int k = 0; k < 3; k++) arm[k] = x[k] + R[3 * k + 2] * rec[4] - xi[k];
    }
  }
  out[0] = fade * f[0];
  out[1] = fade * f[1];
  out[2] = fade * f[2];
  out[3] = fade * (arm[1] * f[2] - arm[2] * f[1]);
  out[4] = fade * (arm[2] * f[0] - arm[0] * f[2]);
  out[5] = fade * (arm[0] * f[1] - arm[1] * f[0]);
  return b;
}

/* MuJoCo's passive-force callback: the drag's generalized forces added to qfrc_passive. */
void rigd_passive(const mjModel* m, mjData* d) {
  const mjtNum* p = drag_params(m);
  if (p == NULL || m->nbody < 2) return;
  int n = (int)p[1];
  double fade = smoothstep(d->time, p[2]);
  /* per body: the wrench on its subtree about its root's subtree com, [torque, force] as
   * cdof's [rot, lin] */
  double sub[6 * m->nbody];
  memset(sub, 0, sizeof sub);
  for (int r = 0; r < n; r++) {
    double wr[6], at[3];
    int b = record_wrench(m, d, p, r, fade, wr, at);
    double rx = at[0], ry = at[1], rz = at[2];
    double* s = sub + 6 * b;
    s[0] += wr[3] + ry * wr[2] - rz * wr[1];
    s[1] += wr[4] + rz * wr[0] - rx * wr[2];
    s[2] += wr[5] + rx * wr[1] - ry * wr[0];
    s[3] += wr[0];
    s[4] += wr[1];
    s[5] += wr[2];
  }
  /* children come after their parents in MuJoCo's body order; a tree's root (parent: the
   * world) keeps its sum, since another tree's reference point differs */
  for (int b = m->nbody - 1; b > 0; b--) {
    int parent = m->body_parentid[b];
    if (parent > 0)
      for (int k = 0; k < 6; k++) sub[6 * parent + k] += sub[6 * b + k];
  }
  for (int i = 0; i < m->nv; i++) {
    const mjtNum* axis = d->cdof + 6 * i;
    const double* s = sub + 6 * m->dof_bodyid[i];
    d->qfrc_passive[i] += axis[0] * s[0] + axis[1] * s[1] + axis[2] * s[2]
                        + axis[3] * s[3] + axis[4] * s[4] + axis[5] * s[5];
  }
}

/* The same wrenches, at each body's COM, into xfrc_applied (bodies without a record: 0).
 * For what reads body forces after the step (mj_rnePostConstraint's cfrc_int) and tests;
 * whoever calls it clears xfrc_applied before the next step, or the drag counts twice. */
void rigd_drag_xfrc(const mjModel* m, mjData* d) {
  const mjtNum* p = drag_params(m);
  if (p == NULL) return;
  int n = (int)p[1];
  double fade = smoothstep(d->time, p[2]);
  memset(d->xfrc_applied, 0, sizeof(mjtNum) * 6 * m->nbody);
  for (int r = 0; r < n; r++) {
    double wr[6], at[3];
    int b = record_wrench(m, d, p, r, fade, wr, at);
    for (int k = 0; k < 6; k++) d->xfrc_applied[6 * b + k] += wr[k];
  }
}

/* A Python extension module only so that setuptools builds and installs this file; the
 * functions above are reached through ctypes by address. */
static struct PyModuleDef drag_module = {PyModuleDef_HEAD_INIT, "_drag", NULL, -1, NULL};
PyMODINIT_FUNC PyInit__drag(void) { return PyModule_Create(&drag_module); }
