// The electrolocation field sensor as a MuJoCo engine plugin ("electrolocation.field").
//
// It computes, inside mj_forward's position stage, what the Python field path computes
// (electrolocation.twin.field.FieldModel.tips_signal_v, summed as twin/field_kernels.py sums it):
// the emitter pair's field (point currents, with the insulating surface's and floor's first-order
// mirrors when `images` is on), solid objects as point dipoles through their polarisation tensors
// (spheres by Eq. 1, ellipsoids and meshes' equivalent ellipsoids), the exact spheres by their
// Legendre series with the tank's reflection group and their dipole polarised again by its own
// images (field_kernels.spheres), vertical columns as a
// line of dipoles by the depth quadrature, and the differential reading dphi(sensor_a) - dphi(sensor_b).
// The amplifier's gain and rails make the second output. With `rig` on, the rig's imperfections
// as electrolocation.twin.realism.RigState.pose_signal_v applies them: the carriage error
// (backlash on the last move's side, lead error, screw wobble), the sensors' misalignment, the
// emitters' own potential difference between the misaligned sensors, and the baseline offset.
// The physics and its sources are written down in twin/field.py and twin/realism.py; this file
// repeats the sums only, term for term in the same order.
//
// Configuration (all inside the model, so the MJCF file is self-contained):
//   attributes  k       I / (4 pi sigma_w) [V m], the emitters' potential scale
//               depth   the water depth D [m] (the floor's mirror plane is z = -D)
//               images  1: the surface and floor mirrors; 0: free space
//               gain    the amplifier's initial gain [V/V] (the state can change it)
//               rail    the amplifier's rails [V]
//               sites   the four electrode sites: emitter +, emitter -, sensor a, sensor b
//               solids  whitespace-separated "body:NAME" or "geom:NAME", one per solid object
//               columns the same for the vertical columns (only their x, y are read)
//               spheres the same for the exact spheres (their series)
//               series  N g1 g2 rel_tol abs_tol: the spheres' c_n tables hold n = 0..N; the first g1
//                       maps of the reflection group carry Eq. 1's term, the first g2 the n >= 2
//                       ones; the truncation rule's relative tolerance and absolute floor [V]
//               walls   M scale: the side walls' images of the exact spheres' Eq. 1 term
//                       (twin.sphere.wall_group; absent: none): M images, each a vertical line of
//                       surface and floor images summed in closed form, scale = 2 / D
//               data    the prefix of the <custom><numeric> fields below
//               rig     1: the rig's imperfections (then the next three); 0 or absent: none
//               joints  the x and y slide joints (their qpos is the reported carriage position)
//               carriage_error  backlash [m], lead error [m/m], screw wobble [m], screw lead [m],
//                               the wobble's phases on x and y [rad]
//               misalignment    sensor a's offset along +x less sensor b's [m]
//               bem     the boundary-element objects, "body:NAME" / "geom:NAME" (absent: none):
//                       their carriage table, bem_sensor.c (its numerics are described there)
//   numerics    <data>solid_tensors   9 per solid: the row-major polarisation tensor A [m^3]
//               <data>column_params   2 per column: q factor chi2 a^2 / 2 [m^2], radius a [m]
//               <data>gauss_legendre  2 Q: Q nodes on [-1, 1], then their Q weights
//               <data>sphere_radius   1 per exact sphere: its radius a [m]
//               <data>sphere_coef     N + 1 per exact sphere: its real c_n, n = 0..N
//               <data>sphere_cstar    1 per exact sphere: max_n |c_n|
//               <data>sphere_group    2 g1: the maps z -> eps z + shift, g1 eps, then g1 shifts [m]
//               <data>sphere_walls    4 M: each wall image's map x -> ex x + sx, y -> ey y + sy,
//                                     as (ex, sx, ey, sy) (with 'walls')
// Sensors: the instance's plugin sensors, in model order: the first reads the differential
// signal [V], the second (optional) the amplifier's output [V]; each of dimension 1.
// State (plugin_state): [gain, rail, the last move's direction on x and y (-1, 0, +1), baseline [V],
// k, the solids' tensors (9 each), the columns' q factors (1 each), the exact spheres' c_n (N + 1
// each), their max |c_n| (1 each)], reset from the attributes
// and numerics; the owner updates it as the run goes (a gain switch, a move, the drifting water).
// Per-data scratch and resolved ids live in plugin_data (init/destroy/copy); nothing is global,
// so two models (or two MjData of one model) in two threads are independent.
//
// The field models the plugin covers are the ones listed above (today's main field model);
// electrolocation.twin.plugin decides per model and keeps the Python callback for the rest.

#define _GNU_SOURCE   // M_PI
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

#include "bem_sensor.h"   // the boundary-element objects' carriage table
#include "words.h"

#define PLUGIN_NAME "electrolocation.field"
// plugin_state: [gain, rail, last move's direction x, y, baseline, k, tensors (9 per solid),
// column strengths (1 per column), spheres' c_n (N + 1 each), max |c_n| (1 each)]; the field part
// so that a rig's drifting water can rebuild it
enum { S_GAIN = 0, S_RAIL, S_DIRX, S_DIRY, S_BASELINE, S_K, S_FIELD };

static const mjtNum kEmpty[1] = {0.0};
static const char* const kAttributes[] = {"k", "depth", "images", "gain", "rail",
                                          "sites", "solids", "columns", "data",
                                          "rig", "joints", "carriage_error", "misalignment",
                                          "spheres", "series", "walls", "bem"};

typedef struct {
  mjtNum k, depth;        // k: the configured value (the state's is the one in use)
  int images;
  int site[4];            // emitter +, emitter -, sensor a, sensor b
  int nsolid, ncolumn, nq;
  int nsphere;            // the exact spheres (their series; twin/field_kernels.py's `spheres`)
  int norder;             // N: each sphere's c_n table holds n = 0..N
  int g1, g2;             // how many of the reflection group's maps carry Eq. 1's term, the n >= 2 ones
  mjtNum rel_tol, abs_tol;   // the series' truncation rule
  int* sphere_id;
  int* sphere_is_geom;
  const mjtNum* sphere_radius;   // (nsphere)
  const mjtNum* sphere_coef;     // (nsphere, N + 1) the configured c_n (the state's are the ones in use)
  const mjtNum* sphere_cstar;    // (nsphere) max_n |c_n|
  int nwall;                     // the side walls' images (0: no walls)
  mjtNum wall_scale;             // 2 / D: a wall image's line of surface and floor images, 2 t / (D |t|^2)
  const mjtNum* walls;           // (nwall, 4) ex, sx, ey, sy
  const mjtNum* eps;             // (g1) the reflection group's maps z -> eps z + shift
  const mjtNum* shift;           // (g1)
  mjtNum* inv_n;                 // (N + 1) 1 / n, the Legendre recurrence's divisor
  mjtNum* sw;                    // (7 g1) the source images' wz, |w|, 1 / |w|^3 (each emitter), terms
  int* solid_id;          // body or geom id of each solid
  int* solid_is_geom;
  int* column_id;
  int* column_is_geom;
  const mjtNum* tensors;  // (nsolid, 9) in m->numeric_data
  const mjtNum* colpar;   // (ncolumn, 2)
  const mjtNum* gl_x;     // (nq)
  const mjtNum* gl_w;     // (nq)
  int sensor_adr[2];      // -1: absent
  int rig;                // the rig's imperfections: carriage error, misalignment, baseline
  int qadr[2];            // the x and y slides' qpos addresses (the reported carriage position)
  mjtNum err[6];          // backlash, lead error, screw wobble [m], screw lead [m], wobble phases
  mjtNum misalignment;    // sensor a's offset along +x less sensor b's [m]
  // scratch, per data
  mjtNum *px, *py, *pz;   // (nsolid) dipole moments
  mjtNum *zq, *wq, *qx, *qy;   // (2 nq) column nodes
  mjtNum *cx, *cy, *cz;   // (nsolid) the solids' centres now
  mjtNum* term;           // (max(nsolid, 2 nq)) one sensor's terms before their sum
  BemTable* bem;          // the boundary-element objects' table (bem_sensor.c), NULL: none
} FieldData;

// ------------------------------------------------------------------------------ configuration
static int read_number(const mjModel* m, int instance, const char* name, mjtNum* out) {
  const char* s = mj_getPluginConfig(m, instance, name);
  if (!s || !*s) {
    mju_warning(PLUGIN_NAME ": attribute '%s' is missing", name);
    return -1;
  }
  char* end;
  *out = strtod(s, &end);
  while (*end == ' ') end++;
  if (*end) {
    mju_warning(PLUGIN_NAME ": attribute '%s' is not a number: '%s'", name, s);
    return -1;
  }
  return 0;
}

static int count_words(const char* s) {
  int n = 0;
  while (*s) {
    while (*s == ' ' || *s == '\t' || *s == '\n') s++;
    if (!*s) break;
    n++;
    while (*s && *s != ' ' && *s != '\t' && *s != '\n') s++;
  }
  return n;
}

// The ids of "body:NAME" / "geom:NAME" words in `s`; -1 on a bad or unknown word.
static int resolve_objects(const mjModel* m, const char* what, const char* s, int n, int* id,
                           int* is_geom) {
  char word[1024];
  for (int i = 0; i < n; i++) {
    while (*s == ' ' || *s == '\t' || *s == '\n') s++;
    int len = 0;
    while (s[len] && s[len] != ' ' && s[len] != '\t' && s[len] != '\n') len++;
    if (len >= (int)sizeof(word)) {
      mju_warning(PLUGIN_NAME ": a name in '%s' is too long", what);
      return -1;
    }
    memcpy(word, s, len);
    word[len] = 0;
    s += len;
    if (!strncmp(word, "body:", 5)) {
      is_geom[i] = 0;
      id[i] = mj_name2id(m, mjOBJ_BODY, word + 5);
    } else if (!strncmp(word, "geom:", 5)) {
      is_geom[i] = 1;
      id[i] = mj_name2id(m, mjOBJ_GEOM, word + 5);
    } else {
      mju_warning(PLUGIN_NAME ": '%s' in '%s' is neither body:NAME nor geom:NAME", word, what);
      return -1;
    }
    if (id[i] < 0) {
      mju_warning(PLUGIN_NAME ": the model has no %s", word);
      return -1;
    }
  }
  return 0;
}

static const mjtNum* numeric(const mjModel* m, const char* prefix, const char* field, int size) {
  char name[1024];
  snprintf(name, sizeof(name), "%s%s", prefix, field);
  int id = mj_name2id(m, mjOBJ_NUMERIC, name);
  if (id < 0) {
    if (size == 0) return kEmpty;   // an empty field need not exist (never read)
    mju_warning(PLUGIN_NAME ": the model has no numeric '%s'", name);
    return NULL;
  }
  if (size >= 0 && m->numeric_size[id] != size) {
    mju_warning(PLUGIN_NAME ": numeric '%s' has %d values, %d expected", name,
                m->numeric_size[id], size);
    return NULL;
  }
  return m->numeric_data + m->numeric_adr[id];
}

static void free_data(FieldData* f) {
  if (!f) return;
  free(f->solid_id);
  free(f->solid_is_geom);
  free(f->column_id);
  free(f->column_is_geom);
  free(f->sphere_id);
  free(f->sphere_is_geom);
  free(f->inv_n);
  free(f->sw);
  free(f->px);
  free(f->py);
  free(f->pz);
  free(f->zq);
  free(f->wq);
  free(f->qx);
  free(f->qy);
  free(f->cx);
  free(f->cy);
  free(f->cz);
  free(f->term);
  bem_free(f->bem);
  free(f);
}

static int alloc_scratch(FieldData* f) {
  int ns = f->nsolid > 0 ? f->nsolid : 1, nc = f->ncolumn > 0 ? f->ncolumn : 1;
  int q2 = 2 * (f->nq > 0 ? f->nq : 1);
  f->solid_id = calloc(ns, sizeof(int));
  f->solid_is_geom = calloc(ns, sizeof(int));
  f->column_id = calloc(nc, sizeof(int));
  f->column_is_geom = calloc(nc, sizeof(int));
  int nx = f->nsphere > 0 ? f->nsphere : 1;
  f->sphere_id = calloc(nx, sizeof(int));
  f->sphere_is_geom = calloc(nx, sizeof(int));
  f->inv_n = calloc(f->norder + 1, sizeof(mjtNum));
  f->sw = calloc(7 * (f->g1 > 0 ? f->g1 : 1), sizeof(mjtNum));
  if (f->inv_n)
    for (int n = 1; n <= f->norder; n++) f->inv_n[n] = 1.0 / n;
  f->px = calloc(ns, sizeof(mjtNum));
  f->py = calloc(ns, sizeof(mjtNum));
  f->pz = calloc(ns, sizeof(mjtNum));
  f->zq = calloc(q2, sizeof(mjtNum));
  f->wq = calloc(q2, sizeof(mjtNum));
  f->qx = calloc(q2, sizeof(mjtNum));
  f->qy = calloc(q2, sizeof(mjtNum));
  f->cx = calloc(ns, sizeof(mjtNum));
  f->cy = calloc(ns, sizeof(mjtNum));
  f->cz = calloc(ns, sizeof(mjtNum));
  f->term = calloc(ns > q2 ? ns : q2, sizeof(mjtNum));
  return (f->cx && f->cy && f->cz && f->term && f->solid_id && f->solid_is_geom && f->column_id && f->column_is_geom && f->sphere_id && f->sphere_is_geom && f->inv_n && f->sw && f->px && f->py &&
          f->pz && f->zq && f->wq && f->qx && f->qy) ? 0 : -1;
}

// "series": N g1 g2 rel_tol abs_tol (the exact spheres' table order, reflection group sizes and
// truncation rule).
static int parse_series(const char* s, int* norder, int* g1, int* g2, mjtNum* rel, mjtNum* abs_tol) {
  double v[5];
  char* end;
  if (!s) return -1;
  for (int i = 0; i < 5; i++) {
    v[i] = strtod(s, &end);
    if (end == s) return -1;
    s = end;
  }
  while (*s == ' ') s++;
  if (*s || v[0] < 1 || v[1] < 1 || v[2] < 0 || v[2] > v[1]) return -1;
  *norder = (int)v[0];
  *g1 = (int)v[1];
  *g2 = (int)v[2];
  if (rel) *rel = v[3];
  if (abs_tol) *abs_tol = v[4];
  return 0;
}

static int read_series(const mjModel* m, int instance, FieldData* f) {
  const char* s = mj_getPluginConfig(m, instance, "series");
  if (parse_series(s, &f->norder, &f->g1, &f->g2, &f->rel_tol, &f->abs_tol)) {
    mju_warning(PLUGIN_NAME ": 'series' must be 'N g1 g2 rel_tol abs_tol' (N >= 1, 0 <= g2 <= g1), got '%s'",
                s ? s : "");
    return -1;
  }
  return 0;
}

static FieldData* create(const mjModel* m, int instance) {
  FieldData* f = calloc(1, sizeof(FieldData));
  if (!f) return NULL;
  mjtNum images;
  if (read_number(m, instance, "k", &f->k) || read_number(m, instance, "depth", &f->depth) ||
      read_number(m, instance, "images", &images)) {
    free_data(f);
    return NULL;
  }
  f->images = images != 0;
  const char* sites = mj_getPluginConfig(m, instance, "sites");
  const char* solids = mj_getPluginConfig(m, instance, "solids");
  const char* columns = mj_getPluginConfig(m, instance, "columns");
  const char* prefix = mj_getPluginConfig(m, instance, "data");
  if (!sites) sites = "emitter_pos emitter_neg sensor_a sensor_b";
  if (!solids) solids = "";
  if (!columns) columns = "";
  if (!prefix) prefix = "";
  f->nsolid = count_words(solids);
  f->ncolumn = count_words(columns);
  const char* spheres = mj_getPluginConfig(m, instance, "spheres");
  if (!spheres) spheres = "";
  f->nsphere = count_words(spheres);
  if (f->nsphere && read_series(m, instance, f)) {
    free_data(f);
    return NULL;
  }
  char gl_name[1024];
  snprintf(gl_name, sizeof(gl_name), "%sgauss_legendre", prefix);
  int gl_id = mj_name2id(m, mjOBJ_NUMERIC, gl_name);
  if (f->ncolumn && (gl_id < 0 || m->numeric_size[gl_id] < 2 || m->numeric_size[gl_id] % 2)) {
    mju_warning(PLUGIN_NAME ": numeric '%s' (Q nodes, then Q weights) is missing or odd", gl_name);
    free_data(f);
    return NULL;
  }
  if (gl_id >= 0) {
    f->nq = m->numeric_size[gl_id] / 2;
    f->gl_x = m->numeric_data + m->numeric_adr[gl_id];
    f->gl_w = f->gl_x + f->nq;
  }
  if (alloc_scratch(f)) {
    free_data(f);
    return NULL;
  }
  f->tensors = numeric(m, prefix, "solid_tensors", 9 * f->nsolid);
  f->colpar = numeric(m, prefix, "column_params", 2 * f->ncolumn);
  if (!f->tensors || !f->colpar ||
      resolve_objects(m, "solids", solids, f->nsolid, f->solid_id, f->solid_is_geom) ||
      resolve_objects(m, "columns", columns, f->ncolumn, f->column_id, f->column_is_geom) ||
      resolve_objects(m, "spheres", spheres, f->nsphere, f->sphere_id, f->sphere_is_geom)) {
    free_data(f);
    return NULL;
  }
  f->sphere_radius = numeric(m, prefix, "sphere_radius", f->nsphere);
  f->sphere_coef = numeric(m, prefix, "sphere_coef", f->nsphere * (f->norder + 1));
  f->sphere_cstar = numeric(m, prefix, "sphere_cstar", f->nsphere);
  const mjtNum* group = numeric(m, prefix, "sphere_group", f->nsphere ? 2 * f->g1 : 0);
  if (!f->sphere_radius || !f->sphere_coef || !f->sphere_cstar || !group) {
    free_data(f);
    return NULL;
  }
  f->eps = group;
  f->shift = group + f->g1;
  const char* walls = mj_getPluginConfig(m, instance, "walls");
  if (walls && *walls) {
    double nw = 0.0, scale = 0.0;
    if (!f->nsphere || sscanf(walls, "%lf %lf", &nw, &scale) != 2 || nw < 1 || !(scale > 0)) {
      mju_warning(PLUGIN_NAME ": 'walls' must be 'M scale' (M >= 1, scale > 0) with exact spheres, got '%s'", walls);
      free_data(f);
      return NULL;
    }
    f->nwall = (int)nw;
    f->wall_scale = scale;
    f->walls = numeric(m, prefix, "sphere_walls", 4 * f->nwall);
    if (!f->walls) {
      free_data(f);
      return NULL;
    }
  }
  if (count_words(sites) != 4) {
    mju_warning(PLUGIN_NAME ": 'sites' must name four sites, got '%s'", sites);
    free_data(f);
    return NULL;
  }
  const char* s = sites;
  for (int i = 0; i < 4; i++) {
    char word[1024];
    next_word(&s, word, (int)sizeof(word));
    f->site[i] = mj_name2id(m, mjOBJ_SITE, word);
    if (f->site[i] < 0) {
      mju_warning(PLUGIN_NAME ": the model has no site '%s'", word);
      free_data(f);
      return NULL;
    }
  }
  mjtNum rig = 0.0;
  if (mj_getPluginConfig(m, instance, "rig") && *mj_getPluginConfig(m, instance, "rig") &&
      read_number(m, instance, "rig", &rig)) {
    free_data(f);
    return NULL;
  }
  f->rig = rig != 0;
  if (f->rig) {
    const char* joints = mj_getPluginConfig(m, instance, "joints");
    const char* err = mj_getPluginConfig(m, instance, "carriage_error");
    char jx[256], jy[256];
    if (!joints || sscanf(joints, "%255s %255s", jx, jy) != 2 || !err ||
        sscanf(err, "%lf %lf %lf %lf %lf %lf", f->err, f->err + 1, f->err + 2, f->err + 3,
               f->err + 4, f->err + 5) != 6 ||
        read_number(m, instance, "misalignment", &f->misalignment)) {
      mju_warning(PLUGIN_NAME ": rig=1 needs 'joints' (two names), 'carriage_error' (6 numbers) "
                  "and 'misalignment'");
      free_data(f);
      return NULL;
    }
    int ix = mj_name2id(m, mjOBJ_JOINT, jx), iy = mj_name2id(m, mjOBJ_JOINT, jy);
    if (ix < 0 || iy < 0) {
      mju_warning(PLUGIN_NAME ": the model has no joint '%s' or '%s'", jx, jy);
      free_data(f);
      return NULL;
    }
    f->qadr[0] = m->jnt_qposadr[ix];
    f->qadr[1] = m->jnt_qposadr[iy];
  }
  int nfound = 0;
  f->sensor_adr[0] = f->sensor_adr[1] = -1;
  if (bem_create(m, instance, prefix, &f->bem)) {
    free_data(f);
    return NULL;
  }
  for (int j = 0; j < m->nsensor; j++) {
    if (m->sensor_type[j] == mjSENS_PLUGIN && m->sensor_plugin[j] == instance) {
      if (nfound >= 2) {
        mju_warning(PLUGIN_NAME ": more than two sensors use one instance");
        free_data(f);
        return NULL;
      }
      f->sensor_adr[nfound++] = m->sensor_adr[j];
    }
  }
  return f;
}

// ------------------------------------------------------------------------------ the field sums
// Each kind of object (or field model) is one function adding its perturbation at the two
// sensors to out[2]; a new kind is a new function and a line in compute().

static inline const mjtNum* centre(const mjData* d, int id, int is_geom) {
  return is_geom ? d->geom_xpos + 3 * id : d->xpos + 3 * id;
}

// Solid objects as point dipoles p = A E(c) (twin/field_kernels.py's `solids`). `images` is a
// constant at each call site (always_inline), so each loop is compiled without the branch and
// the per-object terms go to the scratch array `term` before a plain sum: the loops vectorise.
static inline __attribute__((always_inline)) void solids_n(
    const FieldData* f, const mjData* d, const mjtNum* st, const mjtNum* ep, const mjtNum* en,
    const mjtNum pts[2][3], mjtNum out[2], const int images) {
  const mjtNum k = st[S_K], depth = f->depth;
  const mjtNum ax = ep[0], ay = ep[1], az = ep[2], bx = en[0], by = en[1], bz = en[2];
  mjtNum *px = f->px, *py = f->py, *pz = f->pz, *term = f->term;
  mjtNum *cx = f->cx, *cy = f->cy, *cz = f->cz;
  const int n = f->nsolid;
  for (int o = 0; o < n; o++) {
    const mjtNum* c = centre(d, f->solid_id[o], f->solid_is_geom[o]);
    cx[o] = c[0];
    cy[o] = c[1];
    cz[o] = c[2];
  }
  const mjtNum* t = st + S_FIELD;
  for (int o = 0; o < n; o++) {
    mjtNum ux = cx[o] - ax, uy = cy[o] - ay, uz = cz[o] - az;
    mjtNum vx = cx[o] - bx, vy = cy[o] - by, vz = cz[o] - bz;
    mjtNum hu = ux * ux + uy * uy, hv = vx * vx + vy * vy;
    mjtNum r2 = hu + uz * uz;
    mjtNum gu = 1.0 / (r2 * sqrt(r2));
    r2 = hv + vz * vz;
    mjtNum gv = 1.0 / (r2 * sqrt(r2));
    mjtNum fz = uz * gu - vz * gv;
    if (images) {
      mjtNum zu = cz[o] + az, zv = cz[o] + bz, g;
      r2 = hu + zu * zu;
      g = 1.0 / (r2 * sqrt(r2));
      gu += g;
      fz += zu * g;
      r2 = hv + zv * zv;
      g = 1.0 / (r2 * sqrt(r2));
      gv += g;
      fz -= zv * g;
      zu = cz[o] + 2.0 * depth + az;
      zv = cz[o] + 2.0 * depth + bz;
      r2 = hu + zu * zu;
      g = 1.0 / (r2 * sqrt(r2));
      gu += g;
      fz += zu * g;
      r2 = hv + zv * zv;
      g = 1.0 / (r2 * sqrt(r2));
      gv += g;
      fz -= zv * g;
    }
    mjtNum fx = k * (ux * gu - vx * gv), fy = k * (uy * gu - vy * gv);
    fz *= k;
    px[o] = t[9 * o + 0] * fx + t[9 * o + 1] * fy + t[9 * o + 2] * fz;
    py[o] = t[9 * o + 3] * fx + t[9 * o + 4] * fy + t[9 * o + 5] * fz;
    pz[o] = t[9 * o + 6] * fx + t[9 * o + 7] * fy + t[9 * o + 8] * fz;
  }
  for (int j = 0; j < 2; j++) {
    const mjtNum qx = pts[j][0], qy = pts[j][1], qz = pts[j][2];
    for (int o = 0; o < n; o++) {
      mjtNum dx = qx - cx[o], dy = qy - cy[o], dz = qz - cz[o];
      mjtNum rho2 = dx * dx + dy * dy, hor = dx * px[o] + dy * py[o];
      mjtNum r2 = rho2 + dz * dz;
      mjtNum v = (hor + dz * pz[o]) / (r2 * sqrt(r2));
      if (images) {
        mjtNum dzm = qz + cz[o];
        r2 = rho2 + dzm * dzm;
        v += (hor - dzm * pz[o]) / (r2 * sqrt(r2));
        dzm = qz + 2.0 * depth + cz[o];
        r2 = rho2 + dzm * dzm;
        v += (hor - dzm * pz[o]) / (r2 * sqrt(r2));
      }
      term[o] = v;
    }
    mjtNum acc = 0.0;
    for (int o = 0; o < n; o++) acc += term[o];
    out[j] += acc;
  }
}

static void add_solids(const FieldData* f, const mjData* d, const mjtNum* st, const mjtNum* ep,
                       const mjtNum* en, const mjtNum pts[2][3], mjtNum out[2]) {
  if (f->images) {
    solids_n(f, d, st, ep, en, pts, out, 1);
  } else {
    solids_n(f, d, st, ep, en, pts, out, 0);
  }
}

// Vertical columns by the depth quadrature (twin/field_kernels.py's `columns`), in the same form.
static inline __attribute__((always_inline)) void columns_n(
    const FieldData* f, const mjData* d, const mjtNum* st, const mjtNum* ep, const mjtNum* en,
    const mjtNum pts[2][3], mjtNum out[2], const int images) {
  const mjtNum k = st[S_K], depth = f->depth;
  const mjtNum* strengths = st + S_FIELD + 9 * f->nsolid;
  const int nq = f->nq, n2 = 2 * f->nq;
  const mjtNum ax = ep[0], ay = ep[1], az = ep[2], bx = en[0], by = en[1], bz = en[2];
  mjtNum *zq = f->zq, *wq = f->wq, *qxs = f->qx, *qys = f->qy, *term = f->term;
  mjtNum zr = 0.0;
  for (int j = 0; j < 2; j++) zr += pts[j][2];
  zr /= 2;
  for (int o = 0; o < f->ncolumn; o++) {
    const mjtNum* c = centre(d, f->column_id[o], f->column_is_geom[o]);
    const mjtNum cx = c[0], cy = c[1];
    const mjtNum strength = strengths[o], radius = f->colpar[2 * o + 1];
    mjtNum r0 = INFINITY;
    for (int j = 0; j < 2; j++) r0 = fmin(r0, hypot(pts[j][0] - cx, pts[j][1] - cy));
    r0 = fmax(r0, radius);
    for (int side = 0; side < 2; side++) {
      mjtNum lo = side == 0 ? atan((-depth - zr) / r0) : 0.0;
      mjtNum hi = side == 0 ? 0.0 : atan(-zr / r0);
      mjtNum half = 0.5 * (hi - lo), mid = 0.5 * (hi + lo);
      for (int q = 0; q < nq; q++) {
        mjtNum t = tan(half * f->gl_x[q] + mid);
        zq[side * nq + q] = zr + r0 * t;
        wq[side * nq + q] = f->gl_w[q] * half * r0 * (1.0 + t * t);
      }
    }
    const mjtNum ux = cx - ax, uy = cy - ay, vx = cx - bx, vy = cy - by;
    const mjtNum hu = ux * ux + uy * uy, hv = vx * vx + vy * vy;
    const mjtNum scale = k * strength;
    for (int q = 0; q < n2; q++) {
      mjtNum z = zq[q], dz = z - az;
      mjtNum r2 = hu + dz * dz;
      mjtNum gu = 1.0 / (r2 * sqrt(r2));
      dz = z - bz;
      r2 = hv + dz * dz;
      mjtNum gv = 1.0 / (r2 * sqrt(r2));
      if (images) {
        mjtNum e = z + az;
        r2 = hu + e * e;
        gu += 1.0 / (r2 * sqrt(r2));
        e = z + bz;
        r2 = hv + e * e;
        gv += 1.0 / (r2 * sqrt(r2));
        e = z + 2.0 * depth + az;
        r2 = hu + e * e;
        gu += 1.0 / (r2 * sqrt(r2));
        e = z + 2.0 * depth + bz;
        r2 = hv + e * e;
        gv += 1.0 / (r2 * sqrt(r2));
      }
      mjtNum s = scale * wq[q];
      qxs[q] = s * (ux * gu - vx * gv);
      qys[q] = s * (uy * gu - vy * gv);
    }
    for (int j = 0; j < 2; j++) {
      const mjtNum dx = pts[j][0] - cx, dy = pts[j][1] - cy, pz = pts[j][2];
      const mjtNum rho2 = dx * dx + dy * dy;
      for (int q = 0; q < n2; q++) {
        mjtNum z = zq[q], dz = pz - z;
        mjtNum r2 = rho2 + dz * dz;
        mjtNum g = 1.0 / (r2 * sqrt(r2));
        if (images) {
          mjtNum e = pz + z;
          r2 = rho2 + e * e;
          g += 1.0 / (r2 * sqrt(r2));
          e = pz + 2.0 * depth + z;
          r2 = rho2 + e * e;
          g += 1.0 / (r2 * sqrt(r2));
        }
        term[q] = (dx * qxs[q] + dy * qys[q]) * g;
      }
      mjtNum acc = 0.0;
      for (int q = 0; q < n2; q++) acc += term[q];
      out[j] += acc;
    }
  }
}

static void add_columns(const FieldData* f, const mjData* d, const mjtNum* st, const mjtNum* ep,
                        const mjtNum* en, const mjtNum pts[2][3], mjtNum out[2]) {
  if (f->images) {
    columns_n(f, d, st, ep, en, pts, out, 1);
  } else {
    columns_n(f, d, st, ep, en, pts, out, 0);
  }
}

// The exact spheres' series (twin/field_kernels.py's `spheres`, the value only: electrolocation.twin.
// sphere.tank_perturbation), term for term in the same order: Eq. 1's term summed over the first g1
// maps of the reflection group for the sources and for the sensor (the dipole scaled by its own
// images' polarisation, computed here from the same maps and c_1, so a moved sphere or a drifted
// water's c_n needs no other data), then the multipoles n >= 2 of each
// (sensor image, source image) pair of the first g2 maps, each pair's series to its own order by the
// truncation rule (the tail bound amp x^2/(1 - x) against max(rel_tol amp x, abs_tol)).
static void add_spheres(const FieldData* f, const mjData* d, const mjtNum* st, const mjtNum* ep,
                        const mjtNum* en, const mjtNum pts[2][3], mjtNum out[2]) {
  const mjtNum k = st[S_K];
  const mjtNum* coefs = st + S_FIELD + 9 * f->nsolid + f->ncolumn;
  const mjtNum* cstars = coefs + f->nsphere * (f->norder + 1);
  const int g1 = f->g1, g2 = f->g2, n_max = f->norder;
  const mjtNum* eps = f->eps;
  const mjtNum* shift = f->shift;
  const mjtNum rel_tol = f->rel_tol, abs_tol = f->abs_tol;
  const mjtNum* inv_n = f->inv_n;
  const mjtNum sgn[2] = {1.0, -1.0};
  for (int o = 0; o < f->nsphere; o++) {
    const mjtNum* c = centre(d, f->sphere_id[o], f->sphere_is_geom[o]);
    const mjtNum cx = c[0], cy = c[1], cz = c[2];
    const mjtNum a = f->sphere_radius[o], cs = cstars[o];
    const mjtNum* coef = coefs + o * (n_max + 1);
    // each source image's wz, |w| and sign / |w|^3, in loops without a sum (they vectorise), then
    // the sums in numba's order (g, then emitter +, -)
    mjtNum *wz0 = f->sw, *wz1 = wz0 + g1, *sd0 = wz1 + g1, *sd1 = sd0 + g1, *w0 = sd1 + g1, *w1 = w0 + g1;
    mjtNum* term = w1 + g1;
    const mjtNum wx0 = ep[0] - cx, wy0 = ep[1] - cy, wx1 = en[0] - cx, wy1 = en[1] - cy;
    const mjtNum h0 = wx0 * wx0 + wy0 * wy0, h1 = wx1 * wx1 + wy1 * wy1;
    const mjtNum ez0 = ep[2], ez1 = en[2];
    for (int g = 0; g < g1; g++) {
      const mjtNum z0 = eps[g] * ez0 + shift[g] - cz, z1 = eps[g] * ez1 + shift[g] - cz;
      const mjtNum d0 = h0 + z0 * z0, d1 = h1 + z1 * z1;
      const mjtNum s0 = sqrt(d0), s1 = sqrt(d1);
      wz0[g] = z0;
      wz1[g] = z1;
      sd0[g] = s0;
      sd1[g] = s1;
      w0[g] = 1.0 / (d0 * s0);
      w1[g] = -1.0 / (d1 * s1);
    }
    mjtNum ux = 0.0, uy = 0.0, uz = 0.0;
    for (int g = 0; g < g1; g++) {
      ux += wx0 * w0[g];
      uy += wy0 * w0[g];
      uz += wz0[g] * w0[g];
      ux += wx1 * w1[g];
      uy += wy1 * w1[g];
      uz += wz1[g] * w1[g];
    }
    // the side walls' images (field_kernels' loop, twin.sphere.wall_lines): each a vertical line of
    // surface and floor images, 2 t / (D |t|^2), t the image's horizontal offset from the centre
    for (int w = 0; w < f->nwall; w++) {
      const mjtNum* wm = f->walls + 4 * w;
      for (int e = 0; e < 2; e++) {
        const mjtNum* src = e ? en : ep;
        const mjtNum tx = wm[0] * src[0] + wm[1] - cx, ty = wm[2] * src[1] + wm[3] - cy;
        const mjtNum q = sgn[e] * f->wall_scale / (tx * tx + ty * ty);
        ux += tx * q;
        uy += ty * q;
      }
    }
    // the dipole polarised again by its own images (twin.sphere.dipole_factors, numba's loop): the
    // field of its images at the centre, G = diag(gh, gh, gz), over the same maps (identity first)
    mjtNum gh = 0.0, gz = 0.0;
    for (int g = 1; g < g1; g++) {
      const mjtNum rz = fabs(eps[g] * cz + shift[g] - cz);
      const mjtNum r3 = 1.0 / (rz * rz * rz);
      gh -= r3;
      gz += 2.0 * eps[g] * r3;
    }
    const mjtNum a3c = coef[1] * a * a * a;
    const mjtNum fh = 1.0 / (1.0 + a3c * gh), fz = 1.0 / (1.0 + a3c * gz);
    ux *= fh;
    uy *= fh;
    uz *= fz;
    const mjtNum pre = k * coef[1] * a * a * a;
    for (int j = 0; j < 2; j++) {
      const mjtNum qx = pts[j][0], qy = pts[j][1], qz = pts[j][2];
      const mjtNum vx = qx - cx, vy = qy - cy;
      const mjtNum hv = vx * vx + vy * vy, uh = ux * vx + uy * vy;
      for (int h = 0; h < g1; h++) {
        const mjtNum vz = eps[h] * qz + shift[h] - cz;
        const mjtNum r2 = hv + vz * vz;
        term[h] = (uh + uz * vz) * (1.0 / (r2 * sqrt(r2)));
      }
      mjtNum acc = 0.0;
      for (int h = 0; h < g1; h++) acc += term[h];
      for (int w = 0; w < f->nwall; w++) {
        const mjtNum* wm = f->walls + 4 * w;
        const mjtNum tx = wm[0] * qx + wm[1] - cx, ty = wm[2] * qy + wm[3] - cy;
        acc += (ux * tx + uy * ty) * (f->wall_scale / (tx * tx + ty * ty));
      }
      mjtNum val = pre * acc;
      for (int h = 0; h < g2; h++) {
        const mjtNum vz = eps[h] * qz + shift[h] - cz;
        const mjtNum rho = sqrt(vx * vx + vy * vy + vz * vz);
        for (int g = 0; g < g2; g++) {
          for (int e = 0; e < 2; e++) {
            const mjtNum wx = e ? wx1 : wx0, wy = e ? wy1 : wy0, wz = e ? wz1[g] : wz0[g];
            const mjtNum dr = (e ? sd1[g] : sd0[g]) * rho;
            const mjtNum x = a * a / dr, fa = a / dr;
            const mjtNum amp = k * cs * fa;
            const mjtNum thr = fmax(rel_tol * amp * x, abs_tol);
            mjtNum tail = amp * x * x / (1.0 - x);
            if (tail <= thr) continue;
            const mjtNum mu = (wx * vx + wy * vy + wz * vz) / dr;
            mjtNum p0 = 1.0, p1 = mu, xn = x, sum = 0.0;
            for (int n = 2; n <= n_max; n++) {
              // numba's fastmath form of ((2n - 1) mu p1 - (n - 1) p0) / n: times a reciprocal
              const mjtNum pn = ((2 * n - 1) * mu * p1 - (n - 1) * p0) * inv_n[n];
              xn *= x;
              sum += coef[n] * xn * pn;
              p0 = p1;
              p1 = pn;
              tail *= x;
              if (tail <= thr) break;
            }
            val += sgn[e] * k * fa * sum;
          }
        }
      }
      out[j] += val;
    }
  }
}

// The emitters' own potential at sensor a less at sensor b (field_kernels.potential_difference):
// zero on the ideal geometry's bisector, not with misaligned sensors.
static mjtNum potential_difference(const FieldData* f, const mjtNum k, const mjtNum* sa,
                                   const mjtNum* sb, const mjtNum* ep, const mjtNum* en) {
  const mjtNum* sensors[2] = {sa, sb};
  const mjtNum* sources[2] = {ep, en};
  mjtNum out = 0.0;
  for (int i = 0; i < 2; i++) {
    const mjtNum s_sign = i == 0 ? 1.0 : -1.0;
    for (int j = 0; j < 2; j++) {
      const mjtNum sign = j == 0 ? 1.0 : -1.0;
      const mjtNum* p = sensors[i];
      const mjtNum* src = sources[j];
      const mjtNum sz = src[2];
      const mjtNum h2 = (p[0] - src[0]) * (p[0] - src[0]) + (p[1] - src[1]) * (p[1] - src[1]);
      out += s_sign * sign / sqrt(h2 + (p[2] - sz) * (p[2] - sz));
      if (f->images) {
        out += s_sign * sign / sqrt(h2 + (p[2] + sz) * (p[2] + sz));
        out += s_sign * sign / sqrt(h2 + (p[2] + 2.0 * f->depth + sz) * (p[2] + 2.0 * f->depth + sz));
      }
    }
  }
  return k * out;
}

// ------------------------------------------------------------------------------ the plugin
static int nstate(const mjModel* m, int instance) {
  const char* solids = mj_getPluginConfig(m, instance, "solids");
  const char* columns = mj_getPluginConfig(m, instance, "columns");
  const char* spheres = mj_getPluginConfig(m, instance, "spheres");
  int nx = spheres ? count_words(spheres) : 0, norder = 0, g1, g2;
  if (nx && parse_series(mj_getPluginConfig(m, instance, "series"), &norder, &g1, &g2, NULL, NULL)) nx = 0;
  // (a bad 'series' fails at init, with its warning)
  return S_FIELD + 9 * (solids ? count_words(solids) : 0) + (columns ? count_words(columns) : 0) +
         nx * (norder + 2);
}

static int nsensordata(const mjModel* m, int instance, int sensor_id) {
  (void)m;
  (void)instance;
  (void)sensor_id;
  return 1;
}

static void reset(const mjModel* m, mjtNum* plugin_state, void* plugin_data, int instance) {
  mjtNum gain = 1.0, rail = INFINITY;
  const char* s = mj_getPluginConfig(m, instance, "gain");
  if (s && *s) gain = strtod(s, NULL);
  s = mj_getPluginConfig(m, instance, "rail");
  if (s && *s) rail = strtod(s, NULL);
  plugin_state[S_GAIN] = gain;
  plugin_state[S_RAIL] = rail;
  plugin_state[S_DIRX] = plugin_state[S_DIRY] = plugin_state[S_BASELINE] = 0.0;
  s = mj_getPluginConfig(m, instance, "k");
  plugin_state[S_K] = s ? strtod(s, NULL) : 0.0;
  const FieldData* f = (const FieldData*)plugin_data;
  if (f) {        // the configured field (init calls reset again once its data exists)
    mju_copy(plugin_state + S_FIELD, f->tensors, 9 * f->nsolid);
    for (int o = 0; o < f->ncolumn; o++) plugin_state[S_FIELD + 9 * f->nsolid + o] = f->colpar[2 * o];
    mjtNum* sp = plugin_state + S_FIELD + 9 * f->nsolid + f->ncolumn;
    mju_copy(sp, f->sphere_coef, f->nsphere * (f->norder + 1));
    mju_copy(sp + f->nsphere * (f->norder + 1), f->sphere_cstar, f->nsphere);
  }
}

static int init(const mjModel* m, mjData* d, int instance) {
  FieldData* f = create(m, instance);
  if (!f) return -1;
  d->plugin_data[instance] = (uintptr_t)f;
  reset(m, d->plugin_state + m->plugin_stateadr[instance], f, instance);
  return 0;
}

static void destroy(mjData* d, int instance) {
  free_data((FieldData*)d->plugin_data[instance]);
  d->plugin_data[instance] = 0;
}

static void copy(mjData* dest, const mjModel* m, const mjData* src, int instance) {
  (void)src;
  // the configuration is the model's; only the scratch is per data: build a fresh one
  FieldData* f = create(m, instance);
  dest->plugin_data[instance] = (uintptr_t)f;
}

static void compute(const mjModel* m, mjData* d, int instance, int capability_bit) {
  (void)capability_bit;
  FieldData* f = (FieldData*)d->plugin_data[instance];
  if (!f) return;
  const mjtNum* st = d->plugin_state + m->plugin_stateadr[instance];
  mjtNum tips[4][3];
  for (int i = 0; i < 4; i++) mju_copy3(tips[i], d->site_xpos + 3 * f->site[i]);
  if (f->rig) {
    // where the carriage really is less where it is reported (RigState._carriage_error)
    const mjtNum x = d->qpos[f->qadr[0]], y = d->qpos[f->qadr[1]];
    mjtNum ex = -0.5 * f->err[0] * st[S_DIRX] + f->err[1] * x;
    mjtNum ey = -0.5 * f->err[0] * st[S_DIRY] + f->err[1] * y;
    if (f->err[2] != 0.0) {
      ex += f->err[2] * sin(2 * M_PI * x / f->err[3] + f->err[4]);
      ey += f->err[2] * sin(2 * M_PI * y / f->err[3] + f->err[5]);
    }
    for (int i = 0; i < 4; i++) {
      tips[i][0] += ex;
      tips[i][1] += ey;
    }
    const mjtNum half = 0.5 * f->misalignment;
    tips[2][0] += half;
    tips[3][0] -= half;
  }
  const mjtNum pts[2][3] = {{tips[2][0], tips[2][1], tips[2][2]}, {tips[3][0], tips[3][1], tips[3][2]}};
  mjtNum out[2] = {0.0, 0.0};
  if (f->nsolid) add_solids(f, d, st, tips[0], tips[1], pts, out);
  if (f->nsphere) add_spheres(f, d, st, tips[0], tips[1], pts, out);
  if (f->ncolumn) add_columns(f, d, st, tips[0], tips[1], pts, out);
  mjtNum signal = out[0] - out[1];
  if (f->bem) signal += bem_signal(f->bem, d, (const mjtNum(*)[3])tips);   // NaN: not on the table
  if (f->rig) signal += potential_difference(f, st[S_K], tips[2], tips[3], tips[0], tips[1]) + st[S_BASELINE];
  mjtNum v = st[S_GAIN] * signal, rail = st[S_RAIL];
  if (v == v) v = v < -rail ? -rail : (v > rail ? rail : v);   // np.clip, NaN kept
  if (f->sensor_adr[0] >= 0) d->sensordata[f->sensor_adr[0]] = signal;
  if (f->sensor_adr[1] >= 0) d->sensordata[f->sensor_adr[1]] = v;
}

// 1 when the library registered its plugin (the engine it is loaded into is the one its headers
// describe), for electrolocation.twin.plugin to check through ctypes.
static int registered = 0;
int electrolocation_field_registered(void) { return registered; }
int electrolocation_field_header_version(void) { return mjVERSION_HEADER; }

mjPLUGIN_LIB_INIT(electrolocation_field) {
  if (mj_version() / 1000 != mjVERSION_HEADER / 1000) {   // another minor release: another ABI
    return;
  }
  mjpPlugin plugin;
  mjp_defaultPlugin(&plugin);
  plugin.name = PLUGIN_NAME;
  plugin.capabilityflags |= mjPLUGIN_SENSOR;
  plugin.nattribute = sizeof(kAttributes) / sizeof(kAttributes[0]);
  plugin.attributes = kAttributes;
  plugin.needstage = mjSTAGE_POS;
  plugin.nstate = nstate;
  plugin.nsensordata = nsensordata;
  plugin.init = init;
  plugin.destroy = destroy;
  plugin.copy = copy;
  plugin.reset = reset;
  plugin.compute = compute;
  mjp_registerPlugin(&plugin);
  registered = 1;
}
