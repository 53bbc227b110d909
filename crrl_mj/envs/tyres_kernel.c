/* The tyre force law of crrl_mj.envs.tyres (TyreSystem.law + apply) in C, for speed.
 *
 * Same formulas, same order of operations as the numpy reference; the numpy path stays the
 * reference (crrl_mj.envs.tyres, CRRL_TYRES_C=0) and tests compare the two.
 * Built on first use with the system C compiler (cc -O2 -shared -fPIC, no MuJoCo headers:
 * every mjData / mjModel array arrives as a pointer). Layout of the arguments:
 *   P: NP parameter rows of W doubles (order in PARAMS below / tyres._KERNEL_PARAMS)
 *   I: NI index rows of W ints (the enum below; tyres.TyreSystem builds them)
 *   D: data pointers: sensordata, ctrl, act, qfrc_applied, site_xmat, gravity, site_xpos, xpos,
 *      xmat, xaxis, xanchor
 * The force of each tyre acts at its contact patch (a radius below the hub, a trail behind it)
 * on the knuckle; it goes straight into qfrc_applied through the knuckle's Jacobian (free
 * joint, suspension slide, steering hinge: what mj_applyFT computes, without its general
 * Jacobian), and the car's own entries of qfrc_applied are overwritten every substep.
 */
#include <math.h>

enum { P_KSUSP, P_CSUSP, P_QSPRING, P_MUNSPRUNG, P_MUA, P_MUB, P_MUFLOOR, P_B, P_C, P_E, P_VLOW,
       P_DRIVEGAIN, P_BRAKEGAIN, P_CRR, P_INVKH, P_KH, P_CH, P_LONGSHARE, P_DRAGQ, P_RADIUS,
       P_NEGTRAIL, P_LOCKING, P_MUSLIDE, NP };
enum { I_VL, I_VT, I_Q, I_QD, I_FOUND, I_CTRL, I_X, I_BRK, I_HOLD, I_KNUCKLE, I_SITE, I_CHASSIS, I_FDOF, I_SDOF,
       I_SJNT, I_HDOF, I_HJNT, NI };

static double clip(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

int crrl_tyres(int W, const double *P, const int *I, double **D, double inv_dt) {
  const double *sens = D[0], *gravity = D[5], *xmat = D[4], *hub = D[6], *bpos = D[7], *bmat = D[8],
               *jaxis = D[9], *janchor = D[10];
  double *ctrl = D[1], *act = D[2], *qfrc = D[3];
  const double gz = gravity[2];
#define PR(row) P[(row) * W + w]
#define IX(row) I[(row) * W + w]
  for (int w = 0; w < W; w++) {  /* the car's entries of qfrc_applied are the tyres' */
    for (int k = 0; k < 6; k++) qfrc[IX(I_FDOF) + k] = 0.0;
    qfrc[IX(I_SDOF)] = 0.0;
    if (IX(I_HDOF) >= 0) qfrc[IX(I_HDOF)] = 0.0;
  }
  for (int w = 0; w < W; w++) {
    double vl = sens[IX(I_VL)], vt = sens[IX(I_VT)], q = sens[IX(I_Q)], qd = sens[IX(I_QD)];
    double fz = PR(P_KSUSP) * q + PR(P_CSUSP) * qd + (-PR(P_KSUSP) * PR(P_QSPRING) - PR(P_MUNSPRUNG) * gz);
    fz = fmax(fz, 0.0) * (sens[IX(I_FOUND)] > 0.0 ? 1.0 : 0.0);
    double fmax_ = fmax(PR(P_MUA) - PR(P_MUB) * fz, PR(P_MUFLOOR)) * fz;
    double avl = fabs(vl);
    double ba = vt * PR(P_B) / fmax(avl, PR(P_VLOW));
    double flat = sin(PR(P_C) * atan(ba - PR(P_E) * (ba - atan(ba))));
    double drv = ctrl[IX(I_CTRL)];
    double x = act[IX(I_X)], brk = act[IX(I_BRK)];
    double cap = brk * PR(P_BRAKEGAIN) + PR(P_CRR) * fz;
    double xlim = cap * PR(P_INVKH);
    double xc = clip(x, -xlim, xlim);
    double rate = (xc - x) * inv_dt + vl;
    double fbrake = clip(PR(P_KH) * xc + PR(P_CH) * vl, -cap, cap);
    double flmax = fmax_ * PR(P_LONGSHARE);
    double flong = clip(drv * PR(P_DRIVEGAIN) - fbrake, -flmax, flmax);
    flat *= -sqrt(fmax(fmax_ * fmax_ - flong * flong, 0.0));
    if (PR(P_LOCKING) != 0.0 && brk * PR(P_BRAKEGAIN) > fmax_ && avl > 0.5) {
      double fs = PR(P_MUSLIDE) * fz / fmax(hypot(vl, vt), 1e-6);
      flong = -fs * vl;
      flat = -fs * vt;
    }
    flong = flong - PR(P_DRAGQ) * vl * avl;
    ctrl[IX(I_HOLD)] = rate;
    const double *xm = xmat + 9 * IX(I_SITE);
    double fx = flong * xm[0] + flat * xm[1];
    double fy = flong * xm[3] + flat * xm[4];
    /* contact patch: a radius below the hub, a trail behind it */
    const double *h = hub + 3 * IX(I_SITE);
    double tr = -PR(P_NEGTRAIL);
    double p[3] = {h[0] - tr * xm[0], h[1] - tr * xm[3], h[2] - PR(P_RADIUS) - tr * xm[6]};
    double F[3] = {fx, fy, 0.0};
    /* free joint: world-frame force; torque about the chassis origin in the chassis frame */
    int fd = IX(I_FDOF);
    const double *c = bpos + 3 * IX(I_CHASSIS), *R = bmat + 9 * IX(I_CHASSIS);
    double r[3] = {p[0] - c[0], p[1] - c[1], p[2] - c[2]};
    double t[3] = {r[1] * F[2] - r[2] * F[1], r[2] * F[0] - r[0] * F[2], r[0] * F[1] - r[1] * F[0]};
    qfrc[fd + 0] += F[0];
    qfrc[fd + 1] += F[1];
    qfrc[fd + 2] += F[2];
    for (int i = 0; i < 3; i++) qfrc[fd + 3 + i] += R[i] * t[0] + R[3 + i] * t[1] + R[6 + i] * t[2];
    /* suspension slide */
    const double *a = jaxis + 3 * IX(I_SJNT);
    qfrc[IX(I_SDOF)] += a[0] * F[0] + a[1] * F[1] + a[2] * F[2];
    /* steering hinge */
    if (IX(I_HDOF) >= 0) {
      const double *ha = jaxis + 3 * IX(I_HJNT), *an = janchor + 3 * IX(I_HJNT);
      double q[3] = {p[0] - an[0], p[1] - an[1], p[2] - an[2]};
      double m[3] = {q[1] * F[2] - q[2] * F[1], q[2] * F[0] - q[0] * F[2], q[0] * F[1] - q[1] * F[0]};
      qfrc[IX(I_HDOF)] += ha[0] * m[0] + ha[1] * m[1] + ha[2] * m[2];
    }
  }
  return 0;
}
