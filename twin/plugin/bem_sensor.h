// The boundary-element objects' carriage table inside the field sensor plugin (bem_sensor.c).
#ifndef ELECTROLOCATION_BEM_SENSOR_H_
#define ELECTROLOCATION_BEM_SENSOR_H_

#include <mujoco/mujoco.h>

typedef struct BemTable BemTable;

// The instance's table from its 'bem' attribute and the <prefix>bem_* numerics: *out is NULL when
// the model has no boundary-element objects. 0 on success, -1 (with a warning) on bad data.
int bem_create(const mjModel* m, int instance, const char* prefix, BemTable** out);
void bem_free(BemTable* t);
// The bem objects' differential reading at the tips (4, 3) (emitter +, emitter -, sensor a,
// sensor b) from the table, or NaN where the table does not serve the pose (the objects not where
// they were set up, the tips not the carriage's rigid pattern at its height, off the grid, a
// stencil too near an object): the owner reads those poses by the Python path.
mjtNum bem_signal(const BemTable* t, const mjData* d, const mjtNum tips[4][3]);

#endif  // ELECTROLOCATION_BEM_SENSOR_H_
