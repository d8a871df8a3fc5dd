// The boundary-element objects ([field] spheres / shapes / columns = "bem") in the field sensor
// plugin: their carriage table (electrolocation.twin.bem_table.CarriageTable), read by cubic
// convolution (Keys, a = -1/2) with the bilinear fallback where the 4 x 4 stencil touches a NaN
// node, in the operations and order of bem_table._table_point, so that a reading agrees with the
// Python path's to the last bits. The table is served under the conditions
// FieldModel.tips_signal_v serves it: the bem objects where they were set up (their centres equal
// to the bit), the four tips the carriage's rigid pattern at its height (each within 1e-12 m of
// the carriage plus its offset, the carriage at z = 0), the carriage on the grid and the reading
// not NaN. Elsewhere the reading is NaN: a direct boundary-element solve (the factorised matrix or
// its reduced response) is not in the plugin, and the twin reads those poses by the Python path.
//
// Configuration (electrolocation.twin.plugin.configure_spec):
//   attribute  bem      whitespace-separated "body:NAME" or "geom:NAME", one per bem object
//   numerics   <data>bem_centres  3 per bem object: its centre at set-up [m]
//              <data>bem_offsets  12: the tips' offsets from the carriage centre [m], rows
//                                 emitter +, emitter -, sensor a, sensor b
//              <data>bem_grid     x0, y0, hx, hy [m], nx, ny: the carriage grid
//              <data>bem_table    nx ny: the readings [V], row-major (x index first), 0 at the nodes
//                                 of bem_nan
//              <data>bem_nan      the flat indices of the table's NaN nodes (poses too near an
//                                 object; absent: none), written apart because MuJoCo's XML
//                                 reader warns at a NaN

#include "bem_sensor.h"
#include "words.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define PLUGIN_NAME "electrolocation.field"

struct BemTable {
  int n;                  // bem objects
  int* id;                // body or geom id of each
  int* is_geom;
  const mjtNum* centres;  // (n, 3) at set-up
  const mjtNum* offsets;  // (4, 3)
  mjtNum x0, y0, hx, hy;
  int nx, ny;
  mjtNum* values;         // (nx, ny), NaN at the bem_nan nodes
  mjtNum* padded;         // (nx + 2, ny + 2): one node each side, extrapolated linearly
};

static const mjtNum* bem_numeric(const mjModel* m, const char* prefix, const char* field, int size) {
  char name[1024];
  snprintf(name, sizeof(name), "%s%s", prefix, field);
  int id = mj_name2id(m, mjOBJ_NUMERIC, name);
  if (id < 0) {
    mju_warning(PLUGIN_NAME ": the model has no numeric '%s'", name);
    return NULL;
  }
  if (size >= 0 && m->numeric_size[id] != size) {
    mju_warning(PLUGIN_NAME ": numeric '%s' has %d values, %d expected", name, m->numeric_size[id], size);
    return NULL;
  }
  return m->numeric_data + m->numeric_adr[id];
}

void bem_free(BemTable* t) {
  if (!t) return;
  free(t->id);
  free(t->is_geom);
  free(t->padded);
  free((void*)t->values);
  free(t);
}

int bem_create(const mjModel* m, int instance, const char* prefix, BemTable** out) {
  *out = NULL;
  const char* words = mj_getPluginConfig(m, instance, "bem");
  if (!words || !*words) return 0;
  BemTable* t = calloc(1, sizeof(BemTable));
  if (!t) return -1;
  for (const char* s = words; *s;) {       // count the words
    while (*s == ' ' || *s == '\t' || *s == '\n') s++;
    if (!*s) break;
    t->n++;
    while (*s && *s != ' ' && *s != '\t' && *s != '\n') s++;
  }
  t->id = calloc(t->n ? t->n : 1, sizeof(int));
  t->is_geom = calloc(t->n ? t->n : 1, sizeof(int));
  if (!t->id || !t->is_geom) {
    bem_free(t);
    return -1;
  }
  const char* s = words;
  for (int i = 0; i < t->n; i++) {
    char word[1024];
    next_word(&s, word, (int)sizeof(word));
    int geom = strncmp(word, "geom:", 5) == 0, body = strncmp(word, "body:", 5) == 0;
    t->is_geom[i] = geom;
    t->id[i] = (geom || body) ? mj_name2id(m, geom ? mjOBJ_GEOM : mjOBJ_BODY, word + 5) : -1;
    if (t->id[i] < 0) {
      mju_warning(PLUGIN_NAME ": bem: the model has no object '%s' (\"body:NAME\" or \"geom:NAME\")", word);
      bem_free(t);
      return -1;
    }
  }
  const mjtNum* grid = bem_numeric(m, prefix, "bem_grid", 6);
  t->centres = bem_numeric(m, prefix, "bem_centres", 3 * t->n);
  t->offsets = bem_numeric(m, prefix, "bem_offsets", 12);
  if (!grid || !t->centres || !t->offsets) {
    bem_free(t);
    return -1;
  }
  t->x0 = grid[0];
  t->y0 = grid[1];
  t->hx = grid[2];
  t->hy = grid[3];
  t->nx = (int)grid[4];
  t->ny = (int)grid[5];
  if (t->nx < 2 || t->ny < 2 || t->nx != grid[4] || t->ny != grid[5] || !(t->hx > 0) || !(t->hy > 0)) {
    mju_warning(PLUGIN_NAME ": bem_grid must be x0 y0 hx hy nx ny with steps > 0 and nx, ny >= 2");
    bem_free(t);
    return -1;
  }
  const mjtNum* table = bem_numeric(m, prefix, "bem_table", t->nx * t->ny);
  const int nx = t->nx, ny = t->ny, py = ny + 2;
  t->padded = table ? malloc(sizeof(mjtNum) * (nx + 2) * py) : NULL;
  t->values = table ? malloc(sizeof(mjtNum) * nx * ny) : NULL;
  if (!t->padded || !t->values) {
    bem_free(t);
    return -1;
  }
  mjtNum* values = t->values;
  memcpy(values, table, sizeof(mjtNum) * nx * ny);
  char nan_name[1024];
  snprintf(nan_name, sizeof(nan_name), "%sbem_nan", prefix);
  const int nan_id = mj_name2id(m, mjOBJ_NUMERIC, nan_name);
  if (nan_id >= 0) {
    const mjtNum* idx = m->numeric_data + m->numeric_adr[nan_id];
    for (int i = 0; i < m->numeric_size[nan_id]; i++) {
      const int k = (int)idx[i];
      if (k < 0 || k >= nx * ny || k != idx[i]) {
        mju_warning(PLUGIN_NAME ": numeric '%s' holds %g, not an index of the %d x %d table", nan_name, idx[i], nx, ny);
        bem_free(t);
        return -1;
      }
      values[k] = NAN;
    }
  }
  // CarriageTable.__post_init__: the rows first (2 v[0] - v[1], v, 2 v[-1] - v[-2]), then the
  // columns of that, each node by the same two operations
  mjtNum* p = t->padded;
  const mjtNum* v = t->values;
  for (int j = 0; j < ny; j++) {
    p[j + 1] = 2 * v[j] - v[ny + j];
    for (int i = 0; i < nx; i++) p[(i + 1) * py + j + 1] = v[i * ny + j];
    p[(nx + 1) * py + j + 1] = 2 * v[(nx - 1) * ny + j] - v[(nx - 2) * ny + j];
  }
  for (int i = 0; i < nx + 2; i++) {
    mjtNum* row = p + i * py;
    row[0] = 2 * row[1] - row[2];
    row[ny + 1] = 2 * row[ny] - row[ny - 1];
  }
  *out = t;
  return 0;
}

static inline void keys_weights(mjtNum t, mjtNum w[4]) {     // bem_table._keys_weights
  const mjtNum t2 = t * t, t3 = t * t * t;
  w[0] = -0.5 * t3 + t2 - 0.5 * t;
  w[1] = 1.5 * t3 - 2.5 * t2 + 1;
  w[2] = -1.5 * t3 + 2 * t2 + 0.5 * t;
  w[3] = 0.5 * t3 - 0.5 * t2;
}

// bem_table._table_point: the table at carriage (x, y), NaN off the grid
static mjtNum table_point(const BemTable* t, mjtNum x, mjtNum y) {
  const int nx = t->nx, ny = t->ny, py = ny + 2;
  const mjtNum fx = (x - t->x0) / t->hx, fy = (y - t->y0) / t->hy;
  if (!(fx >= 0 && fx <= nx - 1 && fy >= 0 && fy <= ny - 1)) return NAN;
  int ix = (int)floor(fx), iy = (int)floor(fy);
  ix = ix < 0 ? 0 : (ix > nx - 2 ? nx - 2 : ix);
  iy = iy < 0 ? 0 : (iy > ny - 2 ? ny - 2 : iy);
  const mjtNum tx = fx - ix, ty = fy - iy;
  mjtNum wx[4], wy[4];
  keys_weights(tx, wx);
  keys_weights(ty, wy);
  mjtNum out = 0.0;
  for (int a = 0; a < 4; a++) {
    const mjtNum* row = t->padded + (ix + a) * py + iy;
    for (int b = 0; b < 4; b++) out += wx[a] * wy[b] * row[b];
  }
  if (isnan(out)) {
    const mjtNum* v = t->values;
    out = ((1 - tx) * (1 - ty) * v[ix * ny + iy] + tx * (1 - ty) * v[(ix + 1) * ny + iy]
           + (1 - tx) * ty * v[ix * ny + iy + 1] + tx * ty * v[(ix + 1) * ny + iy + 1]);
  }
  return out;
}

mjtNum bem_signal(const BemTable* t, const mjData* d, const mjtNum tips[4][3]) {
  for (int i = 0; i < t->n; i++) {          // FieldModel._bem_same_centres: equal to the bit
    const mjtNum* c = (t->is_geom[i] ? d->geom_xpos : d->xpos) + 3 * t->id[i];
    const mjtNum* c0 = t->centres + 3 * i;
    if (c[0] != c0[0] || c[1] != c0[1] || c[2] != c0[2]) return NAN;
  }
  const mjtNum* o = t->offsets;
  const mjtNum x = tips[0][0] - o[0], y = tips[0][1] - o[1], z = tips[0][2] - o[2];
  if (!(fabs(z) < 1e-12)) return NAN;
  for (int r = 1; r < 4; r++) {             // FieldModel.tips_signal_v's rigid pattern
    if (!(fabs(tips[r][0] - o[3 * r] - x) < 1e-12 && fabs(tips[r][1] - o[3 * r + 1] - y) < 1e-12 &&
          fabs(tips[r][2] - o[3 * r + 2] - z) < 1e-12))
      return NAN;
  }
  return table_point(t, x, y);
}
