import numpy as np, reflections_check as r
from electrolocation.models.scene import load_scene
sc = load_scene('large-steel-fresh')
c = np.array(sc.objects[0].position_m); a=sc.objects[0].radius_m
mz = r.maps(400, 0.16)
offs = sc.electrodes.offsets_m()
ax = sc.image_grid.axis_m()[::3]; car = np.array([[x,y,0] for x in ax for y in ax])
ep, en, sa, sb = [car + offs[k] for k in ('emitter_pos','emitter_neg','sensor_a','sensor_b')]
def wall_maps(width, order):
    out = []
    for m in range(-order, order + 1):
        if 2 * abs(m) <= order: out.append((1.0, 2.0 * m * width))
        refl = 2 * m + 1 if m >= 0 else -2 * m - 1
        if refl <= order: out.append((-1.0, (2.0 * m + 1.0) * width))
    return out
def reading(order):
    hm = [(ex, sx, ey, sy) for ex, sx in wall_maps(0.75, order) for ey, sy in wall_maps(0.75, order)]
    e = np.zeros(ep.shape)
    for src, sign in ((ep, 1.0), (en, -1.0)):
        for ex, sx, ey, sy in hm:
            q = src.copy(); q[:,0] = ex*src[:,0]+sx; q[:,1] = ey*src[:,1]+sy
            w = c - r.image(q, mz); e += sign * (w / np.linalg.norm(w, axis=-1, keepdims=True) ** 3).sum(0)
    p = a**3 * e; out = np.zeros(len(car))
    for pts, s in ((sa, 1.0), (sb, -1.0)):
        for ex, sx, ey, sy in hm:
            cw = np.array([ex*c[0]+sx, ey*c[1]+sy, c[2]]); out += s * r.dipole_potential(p*[ex,ey,1.0], cw, pts, mz)
    return out
base = reading(0); pk = abs(base).max()
for order in (1, 2, 4, 8, 12):
    d = reading(order) - base
    print(order, 'largest change / Eq.1 peak %.3e' % (abs(d).max()/pk), 'median rel (>0.1 pk) %.3e' % np.median(abs(d[abs(base)>0.1*pk]/base[abs(base)>0.1*pk])), flush=True)
