/* The grid kernels in C: breadth-first distance fields, path extraction, the lidar,
 * line of sight and nearest cells.
 *
 * A plain CPython extension that takes its arrays through the buffer protocol (no numpy
 * headers). The wrappers in worldsim/kernels.py allocate every array with the right dtype
 * and C order and check the shapes; these functions only index. Each releases the GIL
 * while it runs. The numba kernels in worldsim/_numba_kernels.py are the same algorithms
 * line for line, and the tests hold both to the slow Python twins.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

/* The 8 moves, orthogonal first: the order fixes tie-breaks in path extraction. */
static const int MOVES[8][2] = {{-1, 0}, {0, 1}, {1, 0}, {0, -1}, {-1, 1}, {1, 1}, {1, -1}, {-1, -1}};

static int need(Py_buffer *b, Py_ssize_t bytes, const char *what) {
    if (b->len < bytes) {
        PyErr_Format(PyExc_ValueError, "%s: buffer of %zd bytes, need %zd", what, b->len, bytes);
        return 0;
    }
    return 1;
}

/* bfs(passable u8[h*w], h, w, sources i32[k*2], k, max_dist, out dist i32[h*w]) */
static PyObject *bfs(PyObject *self, PyObject *args) {
    Py_buffer pb, sb, db;
    Py_ssize_t h, w, k;
    long long max_dist;
    if (!PyArg_ParseTuple(args, "y*nny*nLw*", &pb, &h, &w, &sb, &k, &max_dist, &db)) return NULL;
    PyObject *ret = NULL;
    int32_t *queue = NULL;
    if (!need(&pb, h * w, "passable") || !need(&sb, k * 2 * 4, "sources") || !need(&db, h * w * 4, "dist")) goto done;
    queue = (int32_t *)malloc(sizeof(int32_t) * (size_t)(h * w > 0 ? h * w : 1));
    if (queue == NULL) { PyErr_NoMemory(); goto done; }
    {
        const uint8_t *passable = (const uint8_t *)pb.buf;
        const int32_t *src = (const int32_t *)sb.buf;
        int32_t *dist = (int32_t *)db.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < h * w; i++) dist[i] = -1;
        Py_ssize_t head = 0, tail = 0;
        for (Py_ssize_t s = 0; s < k; s++) {
            long r = src[2 * s], c = src[2 * s + 1];
            if (0 <= r && r < h && 0 <= c && c < w && passable[r * w + c] && dist[r * w + c] < 0) {
                dist[r * w + c] = 0;
                queue[tail++] = (int32_t)(r * w + c);
            }
        }
        while (head < tail) {
            int32_t cell = queue[head++];
            long r = cell / w, c = cell - (cell / w) * w;
            long long d = (long long)dist[cell] + 1;
            if (max_dist >= 0 && d > max_dist) continue;
            for (int m = 0; m < 8; m++) {
                long dr = MOVES[m][0], dc = MOVES[m][1];
                long nr = r + dr, nc = c + dc;
                if (nr < 0 || nr >= h || nc < 0 || nc >= w) continue;
                if (dist[nr * w + nc] >= 0 || !passable[nr * w + nc]) continue;
                if (m >= 4 && !(passable[(r + dr) * w + c] && passable[r * w + c + dc])) continue;
                dist[nr * w + nc] = (int32_t)d;
                queue[tail++] = (int32_t)(nr * w + nc);
            }
        }
        Py_END_ALLOW_THREADS
    }
    ret = Py_None;
    Py_INCREF(ret);
done:
    free(queue);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&sb);
    PyBuffer_Release(&db);
    return ret;
}

/* extract(dist i32[h*w], passable u8[h*w], h, w, goal_r, goal_c, out path i32[(n+1)*2]) */
static PyObject *extract(PyObject *self, PyObject *args) {
    Py_buffer db, pb, ob;
    Py_ssize_t h, w, gr, gc;
    if (!PyArg_ParseTuple(args, "y*y*nnnnw*", &db, &pb, &h, &w, &gr, &gc, &ob)) return NULL;
    PyObject *ret = NULL;
    if (!need(&db, h * w * 4, "dist") || !need(&pb, h * w, "passable")) goto done;
    if (gr < 0 || gr >= h || gc < 0 || gc >= w) { PyErr_SetString(PyExc_ValueError, "goal outside the map"); goto done; }
    {
        const int32_t *dist = (const int32_t *)db.buf;
        const uint8_t *passable = (const uint8_t *)pb.buf;
        int32_t *path = (int32_t *)ob.buf;
        long n = dist[gr * w + gc];
        if (n < 0 || !need(&ob, (Py_ssize_t)(n + 1) * 2 * 4, "path")) {
            if (n < 0) PyErr_SetString(PyExc_ValueError, "goal is unreachable");
            goto done;
        }
        long r = (long)gr, c = (long)gc;
        path[2 * n] = (int32_t)r;
        path[2 * n + 1] = (int32_t)c;
        for (long k = n - 1; k >= 0; k--) {
            for (int m = 0; m < 8; m++) {
                long dr = MOVES[m][0], dc = MOVES[m][1];
                long pr = r - dr, pc = c - dc;
                if (pr < 0 || pr >= h || pc < 0 || pc >= w || dist[pr * w + pc] != k) continue;
                if (m >= 4 && !(passable[(pr + dr) * w + pc] && passable[pr * w + pc + dc])) continue;
                r = pr;
                c = pc;
                break;
            }
            path[2 * k] = (int32_t)r;
            path[2 * k + 1] = (int32_t)c;
        }
    }
    ret = Py_None;
    Py_INCREF(ret);
done:
    PyBuffer_Release(&db);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&ob);
    return ret;
}

/* Whether the segment between the centres of cells (r0, c0) and (r1, c1), sampled every quarter
   cell of its length (ends excluded), meets no occupied cell on the map. */
static int los_sampled_pair(const uint8_t *occ, Py_ssize_t h, Py_ssize_t w, int64_t r0, int64_t c0, int64_t r1,
                            int64_t c1) {
    double fr = (double)r0 + 0.5, fc = (double)c0 + 0.5;
    double dr = (double)(r1 - r0), dc = (double)(c1 - c0);
    long steps = (long)ceil(sqrt(dr * dr + dc * dc) / 0.25);
    for (long s = 1; s < steps; s++) {
        double t = (double)s / (double)steps;
        long r = (long)floor(fr + t * dr), c = (long)floor(fc + t * dc);
        if (0 <= r && r < h && 0 <= c && c < w && occ[r * w + c]) return 0;
    }
    return 1;
}

/* Whether the segment between the centres of cells (r0, c0) and (r1, c1) crosses no occupied
   cell: it walks the cells whose inside the segment crosses, in order, in integers (the row
   edge k is crossed at t = (2k - 1) / (2 |dr|), the column edge m at (2m - 1) / (2 |dc|)); where
   it passes exactly through a corner, both cells beside the corner count, as for motion. The two
   robots' own cells, and cells off the map (a prediction's extrapolated robot may stand there),
   block nothing. */
#define WALL(r, c) ((r) >= 0 && (r) < h && (c) >= 0 && (c) < w && occ[(r) * w + (c)])
static int los_exact_pair(const uint8_t *occ, Py_ssize_t h, Py_ssize_t w, int64_t r0, int64_t c0, int64_t r1,
                          int64_t c1) {
    int64_t ar = r1 > r0 ? r1 - r0 : r0 - r1, ac = c1 > c0 ? c1 - c0 : c0 - c1;
    int64_t sr = r1 > r0 ? 1 : -1, sc = c1 > c0 ? 1 : -1;
    int64_t r = r0, c = c0, kr = 1, kc = 1;
    while (kr <= ar || kc <= ac) {
        int64_t row_t = kr <= ar ? (2 * kr - 1) * ac : INT64_MAX;  /* both scaled by 2 |dr| |dc| */
        int64_t col_t = kc <= ac ? (2 * kc - 1) * ar : INT64_MAX;
        if (row_t == col_t) {
            if (WALL(r + sr, c) || WALL(r, c + sc)) return 0;
            r += sr, c += sc, kr++, kc++;
        } else if (row_t < col_t) {
            r += sr, kr++;
        } else {
            c += sc, kc++;
        }
        if (WALL(r, c) && !(r == r1 && c == c1)) return 0;
    }
    return 1;
}
#undef WALL

typedef int (*pair_fn)(const uint8_t *, Py_ssize_t, Py_ssize_t, int64_t, int64_t, int64_t, int64_t);

/* (occupied u8[h*w], h, w, pos i64[n*2], n, out u8[n*n]): ``pair`` for every pair of robots */
static PyObject *los_all_pairs(PyObject *args, pair_fn pair) {
    Py_buffer ob, pb, rb;
    Py_ssize_t h, w, n;
    if (!PyArg_ParseTuple(args, "y*nny*nw*", &ob, &h, &w, &pb, &n, &rb)) return NULL;
    PyObject *ret = NULL;
    if (!need(&ob, h * w, "occupied") || !need(&pb, n * 2 * 8, "pos") || !need(&rb, n * n, "out")) goto done;
    {
        const uint8_t *occ = (const uint8_t *)ob.buf;
        const int64_t *pos = (const int64_t *)pb.buf;
        uint8_t *out = (uint8_t *)rb.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) out[i * n + i] = 1;
        for (Py_ssize_t i = 0; i < n; i++) {
            for (Py_ssize_t j = i + 1; j < n; j++) {
                uint8_t ok = (uint8_t)pair(occ, h, w, pos[2 * i], pos[2 * i + 1], pos[2 * j], pos[2 * j + 1]);
                out[i * n + j] = ok;
                out[j * n + i] = ok;
            }
        }
        Py_END_ALLOW_THREADS
    }
    ret = Py_None;
    Py_INCREF(ret);
done:
    PyBuffer_Release(&ob);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&rb);
    return ret;
}

static PyObject *los_pairs(PyObject *self, PyObject *args) { return los_all_pairs(args, los_sampled_pair); }

/* a function of its own, not a flag of los_pairs: a build from before it keeps working for the
   sampled check (worldsim.kernels says to rebuild when the exact one is asked of it) */
static PyObject *los_pairs_exact(PyObject *self, PyObject *args) { return los_all_pairs(args, los_exact_pair); }

/* nearest_cells(cells f64[m*2], m, points f64[k*2], k, out i64[k]) */
static PyObject *nearest_cells(PyObject *self, PyObject *args) {
    Py_buffer cb, pb, ob;
    Py_ssize_t m, k;
    if (!PyArg_ParseTuple(args, "y*ny*nw*", &cb, &m, &pb, &k, &ob)) return NULL;
    PyObject *ret = NULL;
    if (!need(&cb, m * 2 * 8, "cells") || !need(&pb, k * 2 * 8, "points") || !need(&ob, k * 8, "out")) goto done;
    {
        const double *cells = (const double *)cb.buf, *pts = (const double *)pb.buf;
        int64_t *out = (int64_t *)ob.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t q = 0; q < k; q++) {
            int64_t best = -1;
            double best_d = INFINITY;
            for (Py_ssize_t c = 0; c < m; c++) {
                double dr = cells[2 * c] - pts[2 * q], dc = cells[2 * c + 1] - pts[2 * q + 1];
                double d = dr * dr + dc * dc;
                if (d < best_d) { best_d = d; best = (int64_t)c; }
            }
            out[q] = best;
        }
        Py_END_ALLOW_THREADS
    }
    ret = Py_None;
    Py_INCREF(ret);
done:
    PyBuffer_Release(&cb);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&ob);
    return ret;
}

/* scan_into(occupied u8[h*w], h, w, beliefs u8[n*h*w], n, team u8[h*w], pos i64[n*2],
 *           offsets i32[R*S*2], R, S, lengths i64[R], who i64[K], K, out i32[M*4], M) -> m */
static PyObject *scan_into(PyObject *self, PyObject *args) {
    Py_buffer ob, bb, tb, pb, fb, lb, wb, rb;
    Py_ssize_t h, w, n, R, S, K, M;
    if (!PyArg_ParseTuple(args, "y*nnw*nw*y*y*nny*y*nw*n", &ob, &h, &w, &bb, &n, &tb, &pb, &fb, &R, &S, &lb, &wb, &K, &rb, &M))
        return NULL;
    PyObject *ret = NULL;
    if (!need(&ob, h * w, "occupied") || !need(&bb, n * h * w, "beliefs") || !need(&tb, h * w, "team") ||
        !need(&pb, n * 2 * 8, "pos") || !need(&fb, R * S * 2 * 4, "offsets") || !need(&lb, R * 8, "lengths") ||
        !need(&wb, K * 8, "who") || !need(&rb, M * 4 * 4, "out"))
        goto done;
    {
        const uint8_t *occ = (const uint8_t *)ob.buf;
        uint8_t *beliefs = (uint8_t *)bb.buf, *team = (uint8_t *)tb.buf;
        const int64_t *pos = (const int64_t *)pb.buf, *lengths = (const int64_t *)lb.buf, *who = (const int64_t *)wb.buf;
        const int32_t *offsets = (const int32_t *)fb.buf;
        int32_t *out = (int32_t *)rb.buf;
        Py_ssize_t cnt = 0;
        int bad = 0;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t q = 0; q < K && !bad; q++) {
            int64_t i = who[q];
            if (i < 0 || i >= n) { bad = 1; break; }
            int64_t r0 = pos[2 * i], c0 = pos[2 * i + 1];
            uint8_t *bel = beliefs + (Py_ssize_t)i * h * w;
            for (Py_ssize_t j = -1; j < R && !bad; j++) {
                int64_t n_steps = j < 0 ? 1 : lengths[j];
                for (int64_t s = 0; s < n_steps; s++) {
                    int64_t r, c;
                    if (j < 0) { r = r0; c = c0; }
                    else { r = r0 + offsets[(j * S + s) * 2]; c = c0 + offsets[(j * S + s) * 2 + 1]; }
                    if (r < 0 || r >= h || c < 0 || c >= w) break;
                    uint8_t code = occ[r * w + c] ? 2 : 1;
                    if (bel[r * w + c] == 0) {
                        if (cnt >= M) { bad = 2; break; }
                        bel[r * w + c] = code;
                        out[cnt * 4] = (int32_t)i;
                        out[cnt * 4 + 1] = (int32_t)r;
                        out[cnt * 4 + 2] = (int32_t)c;
                        out[cnt * 4 + 3] = code;
                        cnt++;
                        if (team[r * w + c] == 0) team[r * w + c] = code;
                    }
                    if (code == 2) break;
                }
            }
        }
        Py_END_ALLOW_THREADS
        if (bad == 1) { PyErr_SetString(PyExc_ValueError, "who: robot index out of range"); goto done; }
        if (bad == 2) { PyErr_SetString(PyExc_ValueError, "out: too small for the scanned cells"); goto done; }
        ret = PyLong_FromSsize_t(cnt);
    }
done:
    PyBuffer_Release(&ob);
    PyBuffer_Release(&bb);
    PyBuffer_Release(&tb);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&fb);
    PyBuffer_Release(&lb);
    PyBuffer_Release(&wb);
    PyBuffer_Release(&rb);
    return ret;
}

static PyMethodDef METHODS[] = {
    {"bfs", bfs, METH_VARARGS, "8-connected BFS distance field without corner cutting."},
    {"extract", extract, METH_VARARGS, "Shortest path from a distance field's source to a goal."},
    {"los_pairs", los_pairs, METH_VARARGS, "Pairwise line of sight between robots' cell centres."},
    {"los_pairs_exact", los_pairs_exact, METH_VARARGS, "Pairwise line of sight, every cell the segment crosses."},
    {"nearest_cells", nearest_cells, METH_VARARGS, "Index of the nearest cell to each point."},
    {"scan_into", scan_into, METH_VARARGS, "Lidar scan of the robots, written into their beliefs."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef MODULE = {PyModuleDef_HEAD_INIT, "_ckernels", "Grid kernels in C.", -1, METHODS};

PyMODINIT_FUNC PyInit__ckernels(void) { return PyModule_Create(&MODULE); }
