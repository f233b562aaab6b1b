/*
 * Compiled kernels of the PUMA 560 model (srtk_cli.puma560).
 *
 * Plain CPython C API and the buffer protocol; no numpy headers. The parameter table is not
 * repeated here: srtk_cli/puma560.py passes it once at import through setup(), which checks it
 * against the DH structure the kernels are specialised for (TWIST, HAS_A, HAS_D). Every kernel
 * takes C-contiguous float64 buffers holding one state or a batch of N states (the batch size
 * follows from the first argument's length), loops over the states in C, and writes into a
 * preallocated output buffer; the cosines and sines of the angles are computed up front, a
 * block of states at a time, by one vectorised loop; the inertia and inverse-dynamics kernels
 * run a group of states at a time in the lanes of vector instructions (LANES). Inputs must be
 * finite and outputs come out finite, or the call raises ValueError naming the argument; the
 * Python wrappers check shapes and dtypes.
 *
 * Conventions: standard DH (link i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)), 3x3 matrices
 * row-major, frame 0 = base, frame i = DH frame i; joint i+1 turns about z of frame i.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define NJ 6
#define PI 3.14159265358979323846

/* The model's parameters, copied in by setup(). */
typedef struct {
    double d[NJ], a[NJ];
    double reach[NJ][3];  /* o_i - o_{i-1} in frame i: (a_i, d_i sin alpha_i, d_i cos alpha_i) */
    double gravity_arm[NJ][3];  /* (mass of links i..6) p_i + m_i s_i, for gravity_torque */
    double h[NJ][3], inertia_o[NJ][6];  /* m s and I + m (|s|^2 1 - s s^T): xx yy zz xy yz xz */
    double mass[NJ], cog[NJ][3], icog[NJ][3], armature[NJ];
    double viscous[NJ], coulomb_pos[NJ], coulomb_neg[NJ];  /* joint side: B G^2, Tc |G| */
    double qlo[NJ], qhi[NJ];
    double gravity;
    int ready;
} Params;

static Params P;

/*
 * The structure of the PUMA's DH table, fixed at compile time so that the kernels skip the
 * terms it zeroes (setup() checks the table against it): alpha_i = TWIST[i] pi/2, and a_i,
 * d_i are 0 unless HAS_A[i], HAS_D[i].
 */
static const int TWIST[NJ] = {1, 0, -1, 1, -1, 0};
static const int HAS_A[NJ] = {0, 1, 1, 0, 0, 0};
static const int HAS_D[NJ] = {1, 0, 1, 1, 0, 0};

#if defined(__GNUC__) && !defined(__clang__)
#define UNROLL _Pragma("GCC unroll 8")
#elif defined(__clang__)
#define UNROLL _Pragma("unroll")
#else
#define UNROLL
#endif

/*
 * States per lane group. A kernel in lane form (LANE_FORM) is written for one state whose
 * values sit ls doubles apart: ls = 1 for one state's arrays as they come (accel), ls = LANES
 * for a group of up to LANES states in structure-of-arrays form, value k of state l at
 * x[k LANES + l]. A lanes_ function runs it over a group by a loop over the lanes; inlined
 * there with all its inner loops unrolled (UNROLL), it is straight-line code, which the
 * compiler vectorises across the lanes: LANES (AVX-512) or LANES / 2 (AVX2) states a vector
 * instruction. A single call is a group of one, run by the loop's scalar remainder. Without
 * FMA contraction every lane does the same IEEE operations in the same order, so a state's
 * result does not depend on its group or on the clone.
 */
#define LANES 8

#if defined(__GNUC__)
#define LANE_FORM static inline __attribute__((always_inline))
#else
#define LANE_FORM static inline
#endif

/* Cosines and sines of one state's joint angles. */
typedef struct {
    const double *c, *s;
} Trig;

/* Poses of the frames 0..NJ in the base frame. */
typedef struct {
    double R[NJ + 1][9];
    double o[NJ + 1][3];
} Frames;

/* ---------------------------------------------------------------- small vector algebra */

static inline double dot3(const double *u, const double *v)
{
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
}

static inline void cross3(const double *u, const double *v, double *w)
{
    double x = u[1] * v[2] - u[2] * v[1];
    double y = u[2] * v[0] - u[0] * v[2];
    double z = u[0] * v[1] - u[1] * v[0];
    w[0] = x;
    w[1] = y;
    w[2] = z;
}

/* w = R v */
static inline void rot(const double *R, const double *v, double *w)
{
    double x = R[0] * v[0] + R[1] * v[1] + R[2] * v[2];
    double y = R[3] * v[0] + R[4] * v[1] + R[5] * v[2];
    double z = R[6] * v[0] + R[7] * v[1] + R[8] * v[2];
    w[0] = x;
    w[1] = y;
    w[2] = z;
}

/* w = R^T v */
static inline void rot_t(const double *R, const double *v, double *w)
{
    double x = R[0] * v[0] + R[3] * v[1] + R[6] * v[2];
    double y = R[1] * v[0] + R[4] * v[1] + R[7] * v[2];
    double z = R[2] * v[0] + R[5] * v[1] + R[8] * v[2];
    w[0] = x;
    w[1] = y;
    w[2] = z;
}

/* z axis (third column) of R */
static inline void zaxis(const double *R, double *z)
{
    z[0] = R[2];
    z[1] = R[5];
    z[2] = R[8];
}

/* wrap an angle to (-pi, pi] */
static inline double wrap(double x)
{
    if (x > -PI && x <= PI)
        return x;
    double r = fmod(x + PI, 2.0 * PI);
    if (r <= 0.0)
        r += 2.0 * PI;
    return r - PI;
}

/* The bits of x, and the double of bits b. */
static inline uint64_t bits(double x)
{
    uint64_t b;
    memcpy(&b, &x, sizeof b);
    return b;
}

static inline double from_bits(uint64_t b)
{
    double x;
    memcpy(&x, &b, sizeof x);
    return x;
}

/* Wider-vector clones of a hot loop, chosen at load time by the CPU (x86-64 Linux, GCC/clang). */
#if defined(__x86_64__) && defined(__linux__) && defined(__has_attribute)
#if __has_attribute(target_clones)
#define VECTOR_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#endif
#endif
#ifndef VECTOR_CLONES
#define VECTOR_CLONES
#endif

#define SINCOS_MAX 1e5  /* beyond this |x| the argument reduction below is not exact enough */

/*
 * s[k] = sin(x[k]), c[k] = cos(x[k]) for k < n, to within one ulp of libm. A branch-free loop
 * the compiler vectorises: x = k pi/2 + r, |r| <= pi/4, with pi/2 in three parts (fdlibm's
 * pio2_1, pio2_2, pio2_2t: k pio2_1 and k pio2_2 are exact for |k| < 2^20), fdlibm's kernel
 * polynomials for sin r and cos r, and the quadrant k mod 4 (from the low bits of the rounded
 * k) swapping them and flipping signs. Angles beyond SINCOS_MAX go to libm. The result is the
 * same bit for bit in each clone (no FMA contraction: -ffp-contract=off).
 */
VECTOR_CLONES static void sincos_n(const double *restrict x, double *restrict s, double *restrict c, int n)
{
    int big = 0;  /* any angle beyond SINCOS_MAX (or NaN): one vectorised reduction */
    for (int k = 0; k < n; k++)
        big |= !(fabs(x[k]) <= SINCOS_MAX);
    for (int k = 0; k < n; k++) {
        const double shift = 0x1.8p52;  /* adding it rounds to an integer, kept in the low bits */
        double t = x[k] * 6.36619772367581382433e-01 + shift;
        double fn = t - shift;
        uint64_t quadrant = bits(t);
        double r = x[k] - fn * 1.57079632673412561417e+00;
        r -= fn * 6.07710050630396597660e-11;
        r -= fn * 2.02226624879595063154e-21;
        double z = r * r, w = z * z;
        double sr = r + z * r * (-1.66666666666666324348e-01 + z * (8.33333333332248946124e-03
                    + z * (-1.98412698298579493134e-04 + z * (2.75573137070700676789e-06
                    + z * (-2.50507602534068634195e-08 + z * 1.58969099521155010221e-10)))));
        double p = z * (4.16666666666666019037e-02 + z * (-1.38888888888741095749e-03
                   + z * 2.48015872894767294178e-05)) + w * w * (-2.75573143513906633035e-07
                   + z * (2.08757232129817482790e-09 + z * -1.13596475577881948265e-11));
        double hz = 0.5 * z, u = 1.0 - hz;
        double cr = u + (((1.0 - u) - hz) + z * p);
        uint64_t swap = -(quadrant & 1), bs = bits(sr), bc = bits(cr);
        s[k] = from_bits(((bs & ~swap) | (bc & swap)) ^ ((quadrant & 2) << 62));
        c[k] = from_bits(((bc & ~swap) | (bs & swap)) ^ (((quadrant + 1) & 2) << 62));
    }
    if (big)  /* rare: a second, scalar pass */
        for (int k = 0; k < n; k++)
            if (!(fabs(x[k]) <= SINCOS_MAX)) {
                s[k] = sin(x[k]);
                c[k] = cos(x[k]);
            }
}

/* ---------------------------------------------------------------- kinematics */

/* Row (x, y, z) of R Rz(q) times Rx(alpha), alpha = twist pi/2: a swap and a sign flip. */
static inline void twist_row(double x, double y, double z, int twist, double *restrict row)
{
    row[0] = x;
    row[1] = twist > 0 ? z : (twist < 0 ? -z : y);
    row[2] = twist > 0 ? -y : (twist < 0 ? y : z);
}

/*
 * Frames 0..n (n <= NJ) of the chain: T_i = T_{i-1} A_i(q_i), A_i = Rz(q) Tz(d) Tx(a) Rx(alpha).
 * Row by row, with (r0, r1, r2) a row of R_{i-1}, (u, v, r2) = (ct r0 + st r1, ct r1 - st r0,
 * r2) is the row of R_{i-1} Rz(q_i), and o_i = o_{i-1} + a u + d r2 (column-wise).
 */
static void chain(const Trig *t, int n, Frames *restrict F)
{
    static const double eye[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    const double *ct = t->c, *st = t->s;
    memcpy(F->R[0], eye, sizeof eye);
    memset(F->o[0], 0, sizeof F->o[0]);
    UNROLL
    for (int i = 0; i < n; i++) {
        const double *Rp = F->R[i], *op = F->o[i], a = P.a[i], d = P.d[i];
        double *Rn = F->R[i + 1], *on = F->o[i + 1];
        const int tw = TWIST[i];
        if (i == 0) {  /* R_0 = 1: the rows of Rz(q_1) */
            twist_row(ct[0], -st[0], 0.0, tw, Rn);
            twist_row(st[0], ct[0], 0.0, tw, Rn + 3);
            twist_row(0.0, 0.0, 1.0, tw, Rn + 6);
        } else {
            for (int r = 0; r < 3; r++) {
                const double r0 = Rp[3 * r], r1 = Rp[3 * r + 1], r2 = Rp[3 * r + 2];
                twist_row(ct[i] * r0 + st[i] * r1, ct[i] * r1 - st[i] * r0, r2, tw, Rn + 3 * r);
            }
        }
        for (int r = 0; r < 3; r++)
            on[r] = op[r];
        if (HAS_A[i])
            for (int r = 0; r < 3; r++)
                on[r] += a * Rn[3 * r];
        if (HAS_D[i])
            for (int r = 0; r < 3; r++)
                on[r] += d * Rp[3 * r + 2];
    }
}

/* Flange pose (4x4, row-major). */
static const char *k_fkine(const double *const *in, const Trig *t, double *T)
{
    (void)in;  /* q enters as its cosines and sines, t */
    Frames F;
    chain(t, NJ, &F);
    for (int r = 0; r < 3; r++) {
        for (int c = 0; c < 3; c++)
            T[4 * r + c] = F.R[NJ][3 * r + c];
        T[4 * r + 3] = F.o[NJ][r];
    }
    T[12] = T[13] = T[14] = 0.0;
    T[15] = 1.0;
    return NULL;
}

/* Geometric Jacobian (6x6, row-major) of the flange in the base frame. */
static const char *k_jacobian(const double *const *in, const Trig *t, double *J)
{
    (void)in;  /* q enters as its cosines and sines, t */
    Frames F;
    chain(t, NJ - 1, &F);  /* frame 6 only turns about z_5: o_6 = o_5 (a_6 = d_6 = 0) */
    for (int j = 0; j < NJ; j++) {
        double z[3], p[3], v[3];
        zaxis(F.R[j], z);
        for (int k = 0; k < 3; k++)
            p[k] = F.o[NJ - 1][k] - F.o[j][k];
        cross3(z, p, v);  /* J_v = z_{j} x (o_n - o_{j}) */
        for (int k = 0; k < 3; k++) {
            J[6 * k + j] = v[k];
            J[6 * (k + 3) + j] = z[k];
        }
    }
    return NULL;
}

/* ---------------------------------------------------------------- dynamics */

/* w = R_i^T v, R_i = Rz(q_i) Rx(alpha_i): frame i-1 coordinates to frame i coordinates. */
static inline void to_link(double c, double s, int twist, const double *v, double *restrict w)
{
    twist_row(c * v[0] + s * v[1], c * v[1] - s * v[0], v[2], twist, w);
}

/* w = R_i v: frame i coordinates to frame i-1 coordinates. */
static inline void from_link(double c, double s, int twist, const double *v, double *restrict w)
{
    double y = twist > 0 ? -v[2] : (twist < 0 ? v[2] : v[1]);
    double z = twist > 0 ? v[1] : (twist < 0 ? -v[1] : v[2]);
    w[0] = c * v[0] - s * y;
    w[1] = s * v[0] + c * y;
    w[2] = z;
}

/*
 * P.reach[i] with the components the DH structure zeroes as constant zeros, for the compiler to
 * fold: (a_i, d_i sin alpha_i, d_i cos alpha_i), alpha_i = 0 or +-pi/2.
 */
static inline void reach(int i, double *restrict r)
{
    r[0] = HAS_A[i] ? P.reach[i][0] : 0.0;
    r[1] = HAS_D[i] && TWIST[i] ? P.reach[i][1] : 0.0;
    r[2] = HAS_D[i] && !TWIST[i] ? P.reach[i][2] : 0.0;
}

/* Component of v along joint i's axis, (0, sin alpha_i, cos alpha_i) in frame i. */
static inline double along_axis(int i, const double *v)
{
    return TWIST[i] > 0 ? v[1] : (TWIST[i] < 0 ? -v[1] : v[2]);
}

/*
 * Recursive Newton-Euler in link coordinates (Luh, Walker and Paul): tau = M qdd + C qd + G,
 * armature included, no friction. Link i's frame has its origin o_i at p_i from o_{i-1} (P.reach)
 * and its COG at s_i (P.cog); joint i turns about (0, sin alpha_i, cos alpha_i) of frame i.
 */
LANE_FORM void newton_euler(const double *restrict ct, const double *restrict st,
                            const double *restrict qd, const double *restrict qdd, int ls,
                            double *restrict tau)
{
    double w[3], wd[3], acc[3];  /* the base is still but accelerates up: gravity on every link */
    double force[NJ][3], moment[NJ][3];

    UNROLL
    for (int i = 0; i < NJ; i++) {
        const double c = ct[i * ls], s = st[i * ls], qdi = qd[i * ls], qddi = qdd[i * ls];
        const double *sc = P.cog[i], *I = P.icog[i];
        double p[3];
        reach(i, p);
        const int tw = TWIST[i];
        double u[3], v[3], e[3], f[3];
        /* w_i = R^T (w + qd z), wd_i = R^T (wd + qdd z + qd w x z), a_i = R^T a + ... */
        if (i == 0) {  /* the base is still: only z components */
            twist_row(0.0, 0.0, qdi, tw, w);
            twist_row(0.0, 0.0, qddi, tw, wd);
            twist_row(0.0, 0.0, P.gravity, tw, u);
        } else {
            u[0] = w[0];
            u[1] = w[1];
            u[2] = w[2] + qdi;
            v[0] = wd[0] + qdi * w[1];
            v[1] = wd[1] - qdi * w[0];
            v[2] = wd[2] + qddi;
            to_link(c, s, tw, u, w);
            to_link(c, s, tw, v, wd);
            to_link(c, s, tw, acc, u);
        }
        /* acceleration of origin i, then of the COG: a + (wd x r + w x (w x r)) */
        if (HAS_A[i] || HAS_D[i]) {  /* else o_i = o_{i-1} */
            cross3(wd, p, e);
            cross3(w, p, v);
            cross3(w, v, f);
            UNROLL
            for (int k = 0; k < 3; k++)
                acc[k] = u[k] + (e[k] + f[k]);
        } else {
            memcpy(acc, u, sizeof acc);
        }
        cross3(wd, sc, e);
        cross3(w, sc, v);
        cross3(w, v, f);
        UNROLL
        for (int k = 0; k < 3; k++)
            force[i][k] = P.mass[i] * (acc[k] + (e[k] + f[k]));
        /* Euler's equation; the inertia is diagonal in link coordinates */
        UNROLL
        for (int k = 0; k < 3; k++)
            u[k] = I[k] * w[k];
        cross3(w, u, v);
        UNROLL
        for (int k = 0; k < 3; k++)
            moment[i][k] = I[k] * wd[k] + v[k];
    }

    double f[3], n[3];  /* on link i from link i-1, frame i */
    UNROLL
    for (int i = NJ - 1; i >= 0; i--) {
        double fr[3], nr[3], u[3], v[3];
        /* f_i = R f_{i+1} + F_i, n_i = R n_{i+1} + p_i x f_i + s_i x F_i + N_i */
        if (i < NJ - 1) {
            from_link(ct[(i + 1) * ls], st[(i + 1) * ls], TWIST[i + 1], f, fr);
            from_link(ct[(i + 1) * ls], st[(i + 1) * ls], TWIST[i + 1], n, nr);
            UNROLL
            for (int k = 0; k < 3; k++)
                f[k] = fr[k] + force[i][k];
        } else {
            memcpy(f, force[i], sizeof f);
        }
        cross3(P.cog[i], force[i], v);
        UNROLL
        for (int k = 0; k < 3; k++)
            v[k] += moment[i][k];
        if (HAS_A[i] || HAS_D[i]) {
            double p[3];
            reach(i, p);
            cross3(p, f, u);
            UNROLL
            for (int k = 0; k < 3; k++)
                v[k] += u[k];
        }
        UNROLL
        for (int k = 0; k < 3; k++)
            n[k] = i < NJ - 1 ? nr[k] + v[k] : v[k];
        tau[i * ls] = along_axis(i, n) + P.armature[i] * qdd[i * ls];
    }
}

static const double ZERO6[NJ] = {0, 0, 0, 0, 0, 0};

VECTOR_CLONES static void lanes_rne(const double *restrict x, const double *restrict c,
                                   const double *restrict s, double *restrict tau, int m)
{
    const double *qd = x, *qdd = x + NJ * LANES;
    for (int l = 0; l < m; l++)
        newton_euler(c + l, s + l, qd + l, qdd + l, LANES, tau + l);
}

/* COG of link i (0-based) in the base frame. */
static inline void cog_point(const Frames *F, int i, double *c)
{
    rot(F->R[i + 1], P.cog[i], c);
    for (int k = 0; k < 3; k++)
        c[k] += F->o[i + 1][k];
}

/*
 * Gravity torque (paper eq. 4): the Newton-Euler recursion in link coordinates at qd = qdd = 0.
 * Every origin then accelerates by g up (g_i = R_i^T g_{i-1}), so the force on links i..6 is
 * (their mass) g_i and the moment about o_{i-1} is n_i = R_{i+1} n_{i+1} + u_i x g_i, u_i =
 * (mass of links i..6) p_i + m_i s_i (P.gravity_arm, a constant).
 */
static void gravity_torque(const Trig *t, double *restrict tau)
{
    double g[NJ][3], n[3] = {0, 0, 0};
    const double g0[3] = {0, 0, P.gravity};
    UNROLL
    for (int i = 0; i < NJ; i++)
        to_link(t->c[i], t->s[i], TWIST[i], i ? g[i - 1] : g0, g[i]);
    UNROLL
    for (int i = NJ - 1; i >= 0; i--) {
        double nr[3], u[3];
        if (i < NJ - 1)
            from_link(t->c[i + 1], t->s[i + 1], TWIST[i + 1], n, nr);
        else
            memset(nr, 0, sizeof nr);
        cross3(P.gravity_arm[i], g[i], u);
        for (int k = 0; k < 3; k++)
            n[k] = nr[k] + u[k];
        tau[i] = along_axis(i, n);
    }
}

static const char *k_gravity(const double *const *in, const Trig *t, double *tau)
{
    (void)in;  /* q enters as its cosines and sines, t */
    gravity_torque(t, tau);
    return NULL;
}

/* Rotational inertia K (xx yy zz xy yz xz) of frame i in frame i-1 axes: R_i K R_i^T. */
static inline void rotate_inertia(double c, double s, int twist, double *K)
{
    double xx = K[0], yy = K[1], zz = K[2], xy = K[3], yz = K[4], xz = K[5];
    if (twist) {  /* Rx(+-pi/2): y and z swap, with a sign */
        double t = yy;
        yy = zz;
        zz = t;
        t = xy;
        xy = -twist * xz;
        xz = twist * t;
        yz = -yz;
    }
    double cc = c * c, ss = s * s, cs = c * s;  /* then Rz(q) */
    K[0] = cc * xx - 2.0 * cs * xy + ss * yy;
    K[1] = ss * xx + 2.0 * cs * xy + cc * yy;
    K[2] = zz;
    K[3] = cs * (xx - yy) + (cc - ss) * xy;
    K[4] = s * xz + c * yz;
    K[5] = c * xz - s * yz;
}

/*
 * Joint-space inertia by the composite-rigid-body algorithm in link coordinates, plus
 * diag(armature). The composite of links i..6 about o_i in frame i: mass m, first moment h,
 * rotational inertia K (link i's own, P.h and P.inertia_o, are constants). From frame i+1 it is
 * moved to o_i (x -> x + r, r = P.reach[i+1]: h += m r, K += 2 (r.h) 1 - r h^T - h r^T
 * + m (|r|^2 1 - r r^T)) and rotated by R_{i+1}. Turning about joint i's axis k through
 * o_{i-1} at unit rate, o_i moves at v = k x r_i and the composite's momentum about o_{i-1} is
 * (L + r_i x p, p) with L = K k + h x v, p = m v + k x h; carried down the chain (rotated by
 * R_j, moved by r_j), its component along joint j's axis is M_ji.
 */
LANE_FORM void inertia_matrix(const double *restrict ct, const double *restrict st, int ls,
                              double *restrict M)
{
    double m = 0.0, h[3] = {0, 0, 0}, K[6] = {0, 0, 0, 0, 0, 0};
    UNROLL
    for (int i = NJ - 1; i >= 0; i--) {
        if (i < NJ - 1) {  /* the composite of links i+1..6 into frame i */
            double r[3];
            reach(i + 1, r);
            if (HAS_A[i + 1] || HAS_D[i + 1]) {
                double rh = dot3(r, h), rr = dot3(r, r);
                K[0] += 2.0 * (rh - r[0] * h[0]) + m * (rr - r[0] * r[0]);
                K[1] += 2.0 * (rh - r[1] * h[1]) + m * (rr - r[1] * r[1]);
                K[2] += 2.0 * (rh - r[2] * h[2]) + m * (rr - r[2] * r[2]);
                K[3] -= r[0] * h[1] + h[0] * r[1] + m * r[0] * r[1];
                K[4] -= r[1] * h[2] + h[1] * r[2] + m * r[1] * r[2];
                K[5] -= r[0] * h[2] + h[0] * r[2] + m * r[0] * r[2];
                UNROLL
                for (int k = 0; k < 3; k++)
                    h[k] += m * r[k];
            }
            double hr[3];
            from_link(ct[(i + 1) * ls], st[(i + 1) * ls], TWIST[i + 1], h, hr);
            memcpy(h, hr, sizeof h);
            rotate_inertia(ct[(i + 1) * ls], st[(i + 1) * ls], TWIST[i + 1], K);
        }
        m += P.mass[i];
        UNROLL
        for (int k = 0; k < 3; k++)
            h[k] += P.h[i][k];
        UNROLL
        for (int k = 0; k < 6; k++)
            K[k] += P.inertia_o[i][k];

        /* unit rotation about joint i's axis k = (0, ky, kz) */
        const double ky = TWIST[i] ? TWIST[i] : 0.0, kz = TWIST[i] ? 0.0 : 1.0;
        double r[3];
        reach(i, r);
        double v[3] = {ky * r[2] - kz * r[1], kz * r[0], -ky * r[0]};
        double L[3], p[3], u[3];
        cross3(h, v, u);
        L[0] = K[3] * ky + K[5] * kz + u[0];
        L[1] = K[1] * ky + K[4] * kz + u[1];
        L[2] = K[4] * ky + K[2] * kz + u[2];
        p[0] = m * v[0] + ky * h[2] - kz * h[1];
        p[1] = m * v[1] + kz * h[0];
        p[2] = m * v[2] - ky * h[0];
        UNROLL
        for (int j = i; j >= 0; j--) {
            if (j < i) {  /* about o_j: into frame j */
                double Lr[3], pr[3];
                from_link(ct[(j + 1) * ls], st[(j + 1) * ls], TWIST[j + 1], L, Lr);
                from_link(ct[(j + 1) * ls], st[(j + 1) * ls], TWIST[j + 1], p, pr);
                memcpy(L, Lr, sizeof L);
                memcpy(p, pr, sizeof p);
            }
            if (HAS_A[j] || HAS_D[j]) {  /* about o_{j-1} */
                double r[3];
                reach(j, r);
                cross3(r, p, u);
                UNROLL
                for (int k = 0; k < 3; k++)
                    L[k] += u[k];
            }
            M[(NJ * j + i) * ls] = M[(NJ * i + j) * ls] = along_axis(j, L);
        }
        M[(NJ * i + i) * ls] += P.armature[i];
    }
}

VECTOR_CLONES static void lanes_inertia(const double *restrict x, const double *restrict c,
                                       const double *restrict s, double *restrict M, int m)
{
    (void)x;  /* q enters as its cosines and sines */
    for (int l = 0; l < m; l++)
        inertia_matrix(c + l, s + l, LANES, M + l);
}

/*
 * C with Christoffel symbols, C_ij = sum_k Gamma_ijk qd_k (so dM/dt - 2C is skew-symmetric):
 * C = sum_i m Jv^T dJv + Jw^T (I_w dJw + (1/2)([w]x I_w - I_w [w]x - [I_w w]x) Jw).
 * m Jv^T dJv is symmetric in the two velocities already; the angular part is the symmetric
 * bilinear form whose diagonal is Jw^T (I_w dJw qd + w x I_w w), using
 * dJw(a) b - dJw(b) a = (Jw a) x (Jw b). Rotor gyroscopic terms are neglected.
 */
static const char *k_coriolis(const double *const *in, const Trig *t, double *C)
{
    const double *qd = in[1];
    Frames F;
    double w[NJ + 1][3], vo[NJ + 1][3], zd[NJ][3];
    chain(t, NJ, &F);
    memset(w[0], 0, sizeof w[0]);
    memset(vo[0], 0, sizeof vo[0]);
    for (int i = 0; i < NJ; i++) {
        double z[3], p[3], t[3];
        zaxis(F.R[i], z);
        cross3(w[i], z, zd[i]);  /* d/dt z_i = w_i x z_i */
        for (int k = 0; k < 3; k++) {
            w[i + 1][k] = w[i][k] + qd[i] * z[k];
            p[k] = F.o[i + 1][k] - F.o[i][k];
        }
        cross3(w[i + 1], p, t);
        for (int k = 0; k < 3; k++)
            vo[i + 1][k] = vo[i][k] + t[k];
    }

    memset(C, 0, NJ * NJ * sizeof(double));
    for (int i = 0; i < NJ; i++) {
        const double *R = F.R[i + 1];
        const double *I = P.icog[i];
        double c[3], vc[3], t[3], wl[3], Iwl[3];
        double Jv[NJ][3], dJv[NJ][3], Jw[NJ][3], IJw[NJ][3], dJw[NJ][3], gyro[NJ][3];
        cog_point(&F, i, c);
        for (int k = 0; k < 3; k++)
            t[k] = c[k] - F.o[i + 1][k];
        cross3(w[i + 1], t, vc);
        for (int k = 0; k < 3; k++)
            vc[k] += vo[i + 1][k];
        rot_t(R, w[i + 1], wl);  /* angular quantities in link coordinates: I is diagonal */
        for (int k = 0; k < 3; k++)
            Iwl[k] = I[k] * wl[k];
        for (int j = 0; j <= i; j++) {
            double z[3], p[3], dp[3], u[3], g1[3], g2[3], g3[3];
            zaxis(F.R[j], z);
            for (int k = 0; k < 3; k++) {
                p[k] = c[k] - F.o[j][k];
                dp[k] = vc[k] - vo[j][k];
            }
            cross3(z, p, Jv[j]);
            cross3(zd[j], p, t);
            cross3(z, dp, u);
            for (int k = 0; k < 3; k++)
                dJv[j][k] = t[k] + u[k];
            rot_t(R, z, Jw[j]);
            rot_t(R, zd[j], dJw[j]);
            for (int k = 0; k < 3; k++)
                IJw[j][k] = I[k] * Jw[j][k];
            cross3(wl, IJw[j], g1);
            cross3(wl, Jw[j], g2);
            cross3(Iwl, Jw[j], g3);
            for (int k = 0; k < 3; k++)  /* (1/2)([w] I - I [w] - [I w]) Jw */
                gyro[j][k] = 0.5 * (g1[k] - I[k] * g2[k] - g3[k]);
        }
        for (int a = 0; a <= i; a++)
            for (int b = 0; b <= i; b++)
                C[NJ * a + b] += P.mass[i] * dot3(Jv[a], dJv[b]) + dot3(IJw[a], dJw[b])
                                 + dot3(Jw[a], gyro[b]);
    }
    return NULL;
}

/* Joint-side friction: -(B G^2) qd - Tc(sign qd) |G|, Coulomb part 0 at qd == 0. */
static void friction_torque(const double *qd, double *tau)
{
    for (int i = 0; i < NJ; i++) {
        double coulomb = qd[i] > 0.0 ? P.coulomb_pos[i] : (qd[i] < 0.0 ? P.coulomb_neg[i] : 0.0);
        tau[i] = -P.viscous[i] * qd[i] - coulomb;
    }
}

static const char *k_friction(const double *const *in, const Trig *t, double *tau)
{
    (void)t;  /* no angles */
    friction_torque(in[0], tau);
    return NULL;
}

/* Solve M x = b in place (b becomes x) by Cholesky; M is overwritten by its factor. */
static int cholesky_solve(double *M, double *b)
{
    for (int j = 0; j < NJ; j++) {
        double s = M[NJ * j + j];
        for (int k = 0; k < j; k++)
            s -= M[NJ * j + k] * M[NJ * j + k];
        if (!(s > 0.0))
            return -1;
        double ljj = sqrt(s);
        M[NJ * j + j] = ljj;
        for (int i = j + 1; i < NJ; i++) {
            double t = M[NJ * i + j];
            for (int k = 0; k < j; k++)
                t -= M[NJ * i + k] * M[NJ * j + k];
            M[NJ * i + j] = t / ljj;
        }
    }
    for (int i = 0; i < NJ; i++) {  /* L y = b */
        double s = b[i];
        for (int k = 0; k < i; k++)
            s -= M[NJ * i + k] * b[k];
        b[i] = s / M[NJ * i + i];
    }
    for (int i = NJ - 1; i >= 0; i--) {  /* L^T x = y */
        double s = b[i];
        for (int k = i + 1; k < NJ; k++)
            s -= M[NJ * k + i] * b[k];
        b[i] = s / M[NJ * i + i];
    }
    return 0;
}

/* Forward dynamics (paper eq. 32 plus friction): qdd = M^-1 (tau + friction - C qd - G). */
static const char *k_accel(const double *const *in, const Trig *t, double *qdd)
{
    const double *qd = in[1], *tau = in[2];
    double M[NJ * NJ], h[NJ], fr[NJ];
    inertia_matrix(t->c, t->s, 1, M);
    newton_euler(t->c, t->s, qd, ZERO6, 1, h);
    friction_torque(qd, fr);
    for (int i = 0; i < NJ; i++)
        qdd[i] = tau[i] + fr[i] - h[i];
    if (cholesky_solve(M, qdd) != 0)
        return "accel: the inertia matrix is not positive definite";
    return NULL;
}

/* ---------------------------------------------------------------- inverse kinematics */

#define HOMOGENEOUS_TOL 1e-6
#define SINGULAR_TOL (20.0 * DBL_EPSILON)  /* as spatialmath's tr2eul */
#define LIMIT_TOL 1e-9                     /* rad; solutions this close to a limit count */
#define WRIST_TOL 1e-10                    /* rad; |q5| below this is the wrist singularity */

/* Is T (row-major 4x4) a rigid transform, to HOMOGENEOUS_TOL? */
static int is_homogeneous(const double *T)
{
    double err = fabs(T[12]) + fabs(T[13]) + fabs(T[14]) + fabs(T[15] - 1.0);
    if (err > HOMOGENEOUS_TOL)
        return 0;
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) {
            double s = T[a] * T[b] + T[4 + a] * T[4 + b] + T[8 + a] * T[8 + b];
            if (fabs(s - (a == b)) > HOMOGENEOUS_TOL)
                return 0;
        }
    double det = T[0] * (T[5] * T[10] - T[6] * T[9]) - T[1] * (T[4] * T[10] - T[6] * T[8])
                 + T[2] * (T[4] * T[9] - T[5] * T[8]);
    return det > 0.0;
}

/*
 * Paper eq. 15: all eight analytic solutions (Paul and Zhang 1986, as rtb's Puma560.ikine_a),
 * in the order lun, luf, ldn, ldf, run, ruf, rdn, rdf; NaN rows where the pose is out of
 * reach. Assumes the PUMA structure: a1 = d2 = 0 and a spherical wrist (a4 = a5 = a6 = d5 =
 * d6 = 0, alpha4 = +pi/2, alpha5 = -pi/2, alpha6 = 0); the lengths come from the table.
 */
static const char *k_ikine(const double *const *in, const Trig *t, double *out)
{
    (void)t;  /* a pose, no angles */
    const double *T = in[0];
    const double a2 = P.a[1], a3 = P.a[2], d3 = P.d[2], d4 = P.d[3];
    const double px = T[3], py = T[7], pz = T[11] - P.d[0];
    if (!is_homogeneous(T))
        return "T must be a homogeneous transform (orthonormal rotation with det +1, "
               "last row 0 0 0 1)";
    for (int k = 0; k < 8 * NJ; k++)
        out[k] = NAN;

    double r = hypot(px, py);
    if (r == 0.0 || r < fabs(d3))
        return NULL;  /* wrist centre closer to the waist axis than the shoulder offset */
    double phi = atan2(py, px), beta = asin(d3 / r);
    for (int arm = 0; arm < 2; arm++) {  /* 0: left, 1: right */
        double q1 = arm ? phi + beta : phi + PI - beta;
        double c1 = cos(q1), s1 = sin(q1);
        double v = px * c1 + py * s1;
        double rr = hypot(v, pz);
        double cpsi = (a2 * a2 - d4 * d4 - a3 * a3 + v * v + pz * pz) / (2.0 * a2 * rr);
        if (!(fabs(cpsi) <= 1.0))
            return NULL;  /* beyond the elbow's reach (the same for both arms) */
        double psi = acos(cpsi);
        for (int elbow = 0; elbow < 2; elbow++) {  /* 0: up, 1: down */
            double n2 = (elbow ? -1.0 : 1.0) * (arm ? 1.0 : -1.0);
            double q2 = atan2(pz, v) + n2 * psi;
            double c2 = cos(q2), s2 = sin(q2);
            double q3 = atan2(a3, d4) - atan2(c2 * v + s2 * pz - a2, c2 * pz - s2 * v);
            /* wrist rotation W = R03^T R = Rz(q4) Ry(-q5) Rz(q6): ZYZ Euler angles */
            double q[3] = {q1, q2, q3}, c[3], s[3], W[9];
            Frames F;
            sincos_n(q, s, c, 3);
            chain(&(Trig){c, s}, 3, &F);
            for (int row = 0; row < 3; row++)
                for (int col = 0; col < 3; col++)
                    W[3 * row + col] = F.R[3][row] * T[col] + F.R[3][3 + row] * T[4 + col]
                                       + F.R[3][6 + row] * T[8 + col];
            for (int flip = 0; flip < 2; flip++) {
                double e1, e2, e3;
                if (fabs(W[2]) < SINGULAR_TOL && fabs(W[5]) < SINGULAR_TOL) {
                    /* wrist singular: q4 = 0, the whole rotation about z goes to q6 */
                    e1 = 0.0;
                    e2 = atan2(W[2], W[8]);
                    e3 = atan2(W[3], W[4]);
                } else {
                    e1 = flip ? atan2(-W[5], -W[2]) : atan2(W[5], W[2]);
                    double ce = cos(e1), se = sin(e1);
                    e2 = atan2(ce * W[2] + se * W[5], W[8]);
                    e3 = atan2(-se * W[0] + ce * W[3], -se * W[1] + ce * W[4]);
                }
                double *row = out + NJ * (4 * arm + 2 * elbow + flip);
                row[0] = wrap(q1);
                row[1] = wrap(q2);
                row[2] = wrap(q3);
                row[3] = wrap(e1);
                row[4] = wrap(-e2);
                row[5] = wrap(e3);
            }
        }
    }
    return NULL;
}

/*
 * The equivalent (mod 2 pi) of angle x within [lo, hi] nearest to p; returns 0 if there is
 * none. |x + 2 pi k - p| is convex in k, so the constrained optimum is the clamped one.
 */
static int nearest_equivalent(double x, double p, double lo, double hi, double *y)
{
    double kmin = ceil((lo - LIMIT_TOL - x) / (2.0 * PI));
    double kmax = floor((hi + LIMIT_TOL - x) / (2.0 * PI));
    if (kmin > kmax)
        return 0;
    double k = fmin(fmax(nearbyint((p - x) / (2.0 * PI)), kmin), kmax);
    *y = fmin(fmax(x + 2.0 * PI * k, lo), hi);
    return 1;
}

/*
 * At the wrist singularity only the sum q4 + q6 = sum (mod 2 pi) is determined. On each branch
 * q4 + q6 = sum + 2 pi k, the cost |q4 - p4| + |q6 - p6| is, with t = q4 - p4 and
 * delta = sum + 2 pi k - p4 - p6, |t| + |delta - t|: convex in t, so the clamp of t = 0 to the
 * interval the joint limits allow is optimal. Writes the best (q4, q6) over the branches.
 */
static void split_wrist(double sum, const double *qp, double *q4, double *q6)
{
    const double lo4 = P.qlo[3], hi4 = P.qhi[3], lo6 = P.qlo[5], hi6 = P.qhi[5];
    double best = INFINITY;
    double kmin = ceil((lo4 + lo6 - sum) / (2.0 * PI));
    double kmax = floor((hi4 + hi6 - sum) / (2.0 * PI));
    for (double k = kmin; k <= kmax; k++) {
        double branch = sum + 2.0 * PI * k, delta = branch - qp[3] - qp[5];
        double tlo = fmax(lo4 - qp[3], delta - (hi6 - qp[5]));
        double thi = fmin(hi4 - qp[3], delta - (lo6 - qp[5]));
        if (tlo > thi)
            continue;
        double t = fmin(fmax(0.0, tlo), thi), cost = fabs(t) + fabs(delta - t);
        if (cost < best) {
            best = cost;
            *q4 = qp[3] + t;
            *q6 = branch - *q4;
        }
    }
}

/* ---------------------------------------------------------------- Python glue */

/* Get a C-contiguous float64 buffer; 0 on success, -1 with an exception set. */
static int get_buffer(PyObject *obj, Py_buffer *view, int writable, const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) != 0) {
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous float64 buffer%s", name,
                     writable ? " (writable)" : "");
        return -1;
    }
    if (view->itemsize != sizeof(double) || view->format == NULL
        || strcmp(view->format, "d") != 0) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_TypeError, "%s must hold float64 values", name);
        return -1;
    }
    return 0;
}

/*
 * Are the n values of x all finite? An exponent of all ones (inf, NaN) carries into the sign
 * bit when one is added to it: a loop of 64-bit integer operations that vectorises.
 */
VECTOR_CLONES static int all_finite(const double *x, Py_ssize_t n)
{
    const uint64_t exponent = 0x7ffULL << 52, one = 1ULL << 52;
    uint64_t bad = 0;
    for (Py_ssize_t k = 0; k < n; k++)
        bad |= (bits(x[k]) & exponent) + one;
    return !(bad >> 63);
}

typedef const char *(*kernel_t)(const double *const *in, const Trig *t, double *out);

/*
 * A kernel in lane form over m <= LANES states in structure-of-arrays form: value k of state l
 * at c[k LANES + l] and s[k LANES + l] for the cosines and sines of input 0 (the angles), at
 * x[(NJ (j - 1) + k) LANES + l] of input j > 0, and at out[k LANES + l] of the output.
 */
typedef void (*lanes_t)(const double *restrict x, const double *restrict c,
                        const double *restrict s, double *restrict out, int m);

typedef struct {
    const char *func;    /* Python-level name, for messages */
    int nin;             /* number of input arguments */
    const char *names[3];
    Py_ssize_t in_size;  /* doubles per state of every input */
    Py_ssize_t out_size; /* doubles per state of the output */
    int finite_out;      /* the output must be finite */
    int angles;          /* the first input is joint angles: hand the kernel their cos and sin */
    kernel_t kernel;     /* one state a call, or NULL and: */
    lanes_t lanes;       /* a lane group a call (angles, then inputs of NJ doubles a state) */
} Spec;

/* Release the first n views of v. */
static void release(Py_buffer *v, int n)
{
    for (int k = 0; k < n; k++)
        PyBuffer_Release(&v[k]);
}

#define BLOCK 64  /* states per block of precomputed cosines and sines */

/*
 * Four doubles a vector, where the compiler offers portable vector shuffles: the transposes
 * below then move 4 x 4 tiles with vector loads, shuffles and stores (TILE = 4); otherwise
 * their scalar remainder loops do everything (TILE = 0).
 */
#if defined(__has_builtin)
#if __has_builtin(__builtin_shufflevector)
#define TILE 4
typedef double tile_row __attribute__((vector_size(4 * sizeof(double))));
typedef uint64_t tile_bits __attribute__((vector_size(4 * sizeof(double))));
#endif
#endif
#ifndef TILE
#define TILE 0
#endif

/* dst[l ne + k] = y[k LANES + l] for the entries e <= k < ne of the lanes l < m, one by one. */
static inline void copy_from_lanes(const double *restrict y, int e, int ne, int m,
                                   double *restrict dst)
{
    for (int l = 0; l < m; l++)
        for (int k = e; k < ne; k++)
            dst[l * ne + k] = y[k * LANES + l];
}

/*
 * dst[l ne + k] = y[k LANES + l] for the ne entries k of the LANES lanes l of a whole group, from
 * structure of arrays back to one state after another. Returns whether they are all finite
 * (as all_finite).
 */
VECTOR_CLONES static int from_lanes(const double *restrict y, int ne, double *restrict dst)
{
    const uint64_t exponent = 0x7ffULL << 52, one = 1ULL << 52;
    uint64_t bad = 0;
    int e = 0;
#if TILE
    tile_bits bad4 = {0, 0, 0, 0};
    for (; e + TILE <= ne; e += TILE)
        for (int l0 = 0; l0 < LANES; l0 += TILE) {
            tile_row a, b, c, d;
            memcpy(&a, y + e * LANES + l0, sizeof a);
            memcpy(&b, y + (e + 1) * LANES + l0, sizeof b);
            memcpy(&c, y + (e + 2) * LANES + l0, sizeof c);
            memcpy(&d, y + (e + 3) * LANES + l0, sizeof d);
            bad4 |= (((tile_bits)a & exponent) + one) | (((tile_bits)b & exponent) + one)
                    | (((tile_bits)c & exponent) + one) | (((tile_bits)d & exponent) + one);
            tile_row ab0 = __builtin_shufflevector(a, b, 0, 4, 2, 6);
            tile_row ab1 = __builtin_shufflevector(a, b, 1, 5, 3, 7);
            tile_row cd0 = __builtin_shufflevector(c, d, 0, 4, 2, 6);
            tile_row cd1 = __builtin_shufflevector(c, d, 1, 5, 3, 7);
            const tile_row col[TILE] = {__builtin_shufflevector(ab0, cd0, 0, 1, 4, 5),
                                        __builtin_shufflevector(ab1, cd1, 0, 1, 4, 5),
                                        __builtin_shufflevector(ab0, cd0, 2, 3, 6, 7),
                                        __builtin_shufflevector(ab1, cd1, 2, 3, 6, 7)};
            for (int l = 0; l < TILE; l++)
                memcpy(dst + (l0 + l) * ne + e, &col[l], sizeof col[0]);
        }
    bad = bad4[0] | bad4[1] | bad4[2] | bad4[3];
#endif
    for (int k = e * LANES; k < ne * LANES; k++)  /* the entries left over */
        bad |= (bits(y[k]) & exponent) + one;
    copy_from_lanes(y, e, ne, LANES, dst);
    return !(bad >> 63);
}

/* x[k LANES + l] = src[l NJ + k] for the NJ entries k of the lanes l < m. */
static inline void to_lanes(const double *restrict src, int m, double *restrict x)
{
    for (int l = 0; l < m; l++)
        for (int k = 0; k < NJ; k++)
            x[k * LANES + l] = src[l * NJ + k];
}

/*
 * Spec's lane kernel over the n states of the inputs v, LANES at a time: the cosines and sines
 * of each group's angles in one vectorised pass, they and the other inputs transposed into
 * structure-of-arrays form, and the kernel's output transposed back, checked as it is copied
 * (a partial group's lanes beyond its states are not the output's). Returns whether all
 * outputs are finite.
 */
static int each_group(const Spec *s, const Py_buffer *v, Py_ssize_t n, double *out)
{
    double x[2 * NJ * LANES], c[NJ * LANES], sn[NJ * LANES], tc[NJ * LANES], ts[NJ * LANES];
    double y[NJ * NJ * LANES];
    int finite = 1;
    for (Py_ssize_t i0 = 0; i0 < n; i0 += LANES) {
        const int m = n - i0 < LANES ? (int)(n - i0) : LANES;
        sincos_n((const double *)v[0].buf + i0 * NJ, ts, tc, NJ * m);
        to_lanes(tc, m, c);
        to_lanes(ts, m, sn);
        for (int j = 1; j < s->nin; j++)
            to_lanes((const double *)v[j].buf + i0 * NJ, m, x + NJ * (j - 1) * LANES);
        s->lanes(x, c, sn, y, m);
        double *dst = out + i0 * s->out_size;
        if (m == LANES) {
            finite &= from_lanes(y, (int)s->out_size, dst);
        } else {
            copy_from_lanes(y, 0, (int)s->out_size, m, dst);
            finite &= all_finite(dst, m * s->out_size);
        }
    }
    return finite;
}

/* Spec's kernel over the n states of the inputs v, one state a call. */
static const char *each_state(const Spec *s, const Py_buffer *v, Py_ssize_t n, double *out)
{
    const char *err = NULL;
    double c[BLOCK * NJ], sn[BLOCK * NJ];
    for (Py_ssize_t i0 = 0; i0 < n && err == NULL; i0 += BLOCK) {
        Py_ssize_t m = n - i0 < BLOCK ? n - i0 : BLOCK;
        if (s->angles)  /* one vectorised pass over the block's angles */
            sincos_n((const double *)v[0].buf + i0 * NJ, sn, c, (int)(m * NJ));
        for (Py_ssize_t i = i0; i < i0 + m && err == NULL; i++) {
            const double *in[3];
            for (int k = 0; k < s->nin; k++)
                in[k] = (const double *)v[k].buf + i * s->in_size;
            const Trig t = {c + (i - i0) * NJ, sn + (i - i0) * NJ};
            err = s->kernel(in, &t, out + i * s->out_size);
        }
    }
    return err;
}

/* Run spec's kernel over the states of args (inputs..., output). */
static PyObject *run(const Spec *s, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[4] = {{0}};
    const char *err = NULL;
    int got = 0;
    if (!P.ready) {
        PyErr_SetString(PyExc_RuntimeError, "srtk_cli._puma560.setup() has not been called");
        return NULL;
    }
    if (nargs != s->nin + 1) {
        PyErr_Format(PyExc_TypeError, "%s expects %d arguments", s->func, s->nin + 1);
        return NULL;
    }
    for (; got <= s->nin; got++)
        if (get_buffer(args[got], &v[got], got == s->nin,
                       got == s->nin ? "out" : s->names[got]) != 0) {
            release(v, got);
            return NULL;
        }
    Py_ssize_t len = v[0].len / (Py_ssize_t)sizeof(double);
    Py_ssize_t n = len / s->in_size;
    if (len != n * s->in_size || v[s->nin].len != n * s->out_size * (Py_ssize_t)sizeof(double)) {
        release(v, got);
        PyErr_Format(PyExc_ValueError, "%s: buffer sizes do not match", s->func);
        return NULL;
    }
    for (int k = 0; k < s->nin; k++) {
        if (v[k].len != v[0].len) {
            release(v, got);
            PyErr_Format(PyExc_ValueError, "%s: %s must have the shape of %s", s->func,
                         s->names[k], s->names[0]);
            return NULL;
        }
        if (!all_finite((const double *)v[k].buf, len)) {
            release(v, got);
            PyErr_Format(PyExc_ValueError, "%s: %s must be finite (it contains NaN or inf)",
                         s->func, s->names[k]);
            return NULL;
        }
    }
    double *out = (double *)v[s->nin].buf;
    int finite = 1;
    if (s->lanes)
        finite = each_group(s, v, n, out);
    else if ((err = each_state(s, v, n, out)) == NULL && s->finite_out)
        finite = all_finite(out, n * s->out_size);
    if (err == NULL && s->finite_out && !finite)
        err = "the result overflowed (inputs too large in magnitude)";
    release(v, got);
    if (err != NULL) {
        PyErr_Format(PyExc_ValueError, "%s: %s", s->func, err);
        return NULL;
    }
    Py_RETURN_NONE;
}

#define DEFINE(fn, nin_, n0, n1, n2, insz, outsz, fin, ang, kern, lanes)                     \
    static const Spec spec_##fn = {#fn, nin_, {n0, n1, n2}, insz, outsz, fin, ang, kern,      \
                                   lanes};                                                    \
    static PyObject *py_##fn(PyObject *self, PyObject *const *args, Py_ssize_t nargs)        \
    {                                                                                        \
        (void)self;                                                                          \
        return run(&spec_##fn, args, nargs);                                                 \
    }

DEFINE(fkine, 1, "q", NULL, NULL, NJ, 16, 1, 1, k_fkine, NULL)
DEFINE(jacobian, 1, "q", NULL, NULL, NJ, NJ * NJ, 1, 1, k_jacobian, NULL)
DEFINE(gravity, 1, "q", NULL, NULL, NJ, NJ, 1, 1, k_gravity, NULL)
DEFINE(inertia, 1, "q", NULL, NULL, NJ, NJ * NJ, 1, 1, NULL, lanes_inertia)
DEFINE(rne, 3, "q", "qd", "qdd", NJ, NJ, 1, 1, NULL, lanes_rne)
DEFINE(coriolis, 2, "q", "qd", NULL, NJ, NJ * NJ, 1, 1, k_coriolis, NULL)
DEFINE(friction, 1, "qd", NULL, NULL, NJ, NJ, 1, 0, k_friction, NULL)
DEFINE(accel, 3, "q", "qd", "tau", NJ, NJ, 1, 1, k_accel, NULL)
DEFINE(ikine, 1, "T", NULL, NULL, 16, 8 * NJ, 0, 0, k_ikine, NULL)

/*
 * nearest(T, q_present, out) -> status: eq. 16, the solution within the joint limits with the
 * smallest sum |q - q_present|, each angle moved by multiples of 2 pi to its equivalent nearest
 * q_present within its limits; at the wrist singularity (|q5| < WRIST_TOL) q4 and q6 share
 * their determined sum so as to change least (split_wrist).
 * Status 0: found (written to out); -1: no finite solution (out of reach); > 0: finite
 * solutions exist but none within the limits, and bit 6 s + j is set where joint j (0-based)
 * of solution s has no equivalent within its limits.
 */
static PyObject *py_nearest(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    static const char *const names[3] = {"T", "q_present", "out"};
    static const Py_ssize_t sizes[3] = {16, NJ, NJ};
    Py_buffer v[3];
    double sols[8 * NJ];
    (void)self;
    if (!P.ready) {
        PyErr_SetString(PyExc_RuntimeError, "srtk_cli._puma560.setup() has not been called");
        return NULL;
    }
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "nearest expects 3 arguments");
        return NULL;
    }
    for (int k = 0; k < 3; k++) {
        if (get_buffer(args[k], &v[k], k == 2, names[k]) != 0) {
            release(v, k);
            return NULL;
        }
        if (v[k].len != sizes[k] * (Py_ssize_t)sizeof(double)) {
            release(v, k + 1);
            PyErr_Format(PyExc_ValueError, "ikine_nearest: %s must hold %zd values", names[k],
                         sizes[k]);
            return NULL;
        }
        if (k < 2 && !all_finite((const double *)v[k].buf, sizes[k])) {
            release(v, k + 1);
            PyErr_Format(PyExc_ValueError,
                         "ikine_nearest: %s must be finite (it contains NaN or inf)", names[k]);
            return NULL;
        }
    }
    const double *in[1] = {(const double *)v[0].buf};
    const double *qp = (const double *)v[1].buf;
    double *out = (double *)v[2].buf;
    const char *err = k_ikine(in, NULL, sols);
    long long status = -1;
    double best = INFINITY;
    for (int s = 0; s < 8 && err == NULL; s++) {
        double cand[NJ], cost = 0.0;
        long long bad = 0;
        double *q = sols + NJ * s;
        if (!isfinite(q[0]))
            continue;
        if (fabs(q[4]) < WRIST_TOL)
            split_wrist(q[3] + q[5], qp, &q[3], &q[5]);
        for (int j = 0; j < NJ; j++) {
            if (nearest_equivalent(q[j], qp[j], P.qlo[j], P.qhi[j], &cand[j]))
                cost += fabs(cand[j] - qp[j]);
            else
                bad |= 1LL << (NJ * s + j);
        }
        if (bad == 0 && cost < best) {
            best = cost;
            memcpy(out, cand, sizeof cand);
        }
        status = (status == -1 ? 0 : status) | bad;
    }
    release(v, 3);
    if (err != NULL) {
        PyErr_Format(PyExc_ValueError, "ikine_nearest: %s", err);
        return NULL;
    }
    return PyLong_FromLongLong(isfinite(best) ? 0 : status);
}

/* setup(d, a, alpha, mass, cog, icog, armature, viscous, coulomb_pos, coulomb_neg, qlim, g) */
static PyObject *py_setup(PyObject *self, PyObject *args)
{
    static const char *const names[11] = {"d", "a", "alpha", "mass", "cog", "icog",
                                          "armature", "viscous", "coulomb_pos", "coulomb_neg",
                                          "qlim"};
    static const Py_ssize_t sizes[11] = {NJ, NJ, NJ, NJ, 3 * NJ, 3 * NJ, NJ, NJ, NJ, NJ,
                                         2 * NJ};
    PyObject *obj[11];
    Py_buffer v[11];
    double g;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOd:setup", &obj[0], &obj[1], &obj[2], &obj[3],
                          &obj[4], &obj[5], &obj[6], &obj[7], &obj[8], &obj[9], &obj[10], &g))
        return NULL;
    for (int k = 0; k < 11; k++) {
        if (get_buffer(obj[k], &v[k], 0, names[k]) != 0) {
            release(v, k);
            return NULL;
        }
        if (v[k].len != sizes[k] * (Py_ssize_t)sizeof(double)
            || !all_finite((const double *)v[k].buf, sizes[k])) {
            release(v, k + 1);
            PyErr_Format(PyExc_ValueError, "setup: %s must hold %zd finite values", names[k],
                         sizes[k]);
            return NULL;
        }
    }
    const double *x[11];
    for (int k = 0; k < 11; k++)
        x[k] = (const double *)v[k].buf;
    for (int i = 0; i < NJ; i++) {
        P.d[i] = x[0][i];
        P.a[i] = x[1][i];
        P.reach[i][0] = x[1][i];
        P.reach[i][1] = TWIST[i] * x[0][i];
        P.reach[i][2] = TWIST[i] ? 0.0 : x[0][i];
        if (fabs(x[2][i] - TWIST[i] * (PI / 2)) > 1e-12 || (!HAS_A[i] && x[1][i] != 0.0)
            || (!HAS_D[i] && x[0][i] != 0.0)) {
            release(v, 11);
            PyErr_Format(PyExc_ValueError, "setup: joint %d breaks the PUMA's DH structure "
                         "(alpha, or a zero a or d)", i + 1);
            return NULL;
        }
        P.mass[i] = x[3][i];
        for (int k = 0; k < 3; k++) {
            P.cog[i][k] = x[4][3 * i + k];
            P.icog[i][k] = x[5][3 * i + k];
        }
        P.armature[i] = x[6][i];
        const double *sc = P.cog[i], *I = P.icog[i], mi = P.mass[i], ss = dot3(sc, sc);
        for (int k = 0; k < 3; k++) {
            P.h[i][k] = mi * sc[k];
            P.inertia_o[i][k] = I[k] + mi * (ss - sc[k] * sc[k]);
        }
        P.inertia_o[i][3] = -mi * sc[0] * sc[1];
        P.inertia_o[i][4] = -mi * sc[1] * sc[2];
        P.inertia_o[i][5] = -mi * sc[0] * sc[2];
        P.viscous[i] = x[7][i];
        P.coulomb_pos[i] = x[8][i];
        P.coulomb_neg[i] = x[9][i];
        P.qlo[i] = x[10][i];
        P.qhi[i] = x[10][NJ + i];
    }
    double tail = 0.0;  /* mass of links i..6 */
    for (int i = NJ - 1; i >= 0; i--) {
        tail += P.mass[i];
        for (int k = 0; k < 3; k++)
            P.gravity_arm[i][k] = tail * P.reach[i][k] + P.h[i][k];
    }
    P.gravity = g;
    P.ready = 1;
    release(v, 11);
    Py_RETURN_NONE;
}

#define FAST(fn, doc) {#fn, (PyCFunction)(void (*)(void))py_##fn, METH_FASTCALL, doc}

static PyMethodDef methods[] = {
    {"setup", py_setup, METH_VARARGS,
     "setup(d, a, alpha, mass, cog, icog, armature, viscous, coulomb_pos, coulomb_neg, qlim, "
     "gravity): load the joint-side parameter table (float64 buffers)."},
    FAST(fkine, "fkine(q, out): flange poses (4x4) of N states."),
    FAST(jacobian, "jacobian(q, out): geometric Jacobians (6x6) of N states."),
    FAST(gravity, "gravity(q, out): gravity torques of N states."),
    FAST(inertia, "inertia(q, out): joint-space inertia matrices of N states."),
    FAST(rne, "rne(q, qd, qdd, out): inverse dynamics of N states."),
    FAST(coriolis, "coriolis(q, qd, out): Coriolis matrices of N states."),
    FAST(friction, "friction(qd, out): joint friction torques of N states."),
    FAST(accel, "accel(q, qd, tau, out): forward dynamics of N states."),
    FAST(ikine, "ikine(T, out): the eight IK solutions (8x6) of N poses."),
    FAST(nearest, "nearest(T, q_present, out) -> status: eq. 16 (0 found, -1 out of reach, "
                  "> 0 bit mask of the joints outside their limits)."),
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_puma560",
    "Compiled kernels of the PUMA 560 model; use srtk_cli.puma560.", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__puma560(void)
{
    return PyModule_Create(&module);
}
