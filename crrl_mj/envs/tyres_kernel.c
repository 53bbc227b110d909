/* The tyre force law of crrl_mj.envs.tyres (TyreSystem.law + apply) in C, for speed.
 *
 * Same formulas, same order of operations as the numpy reference; the numpy path stays the
 * reference (crrl_mj.envs.tyres, CRRL_TYRES_C=0) and tests compare the two.
 * Built on first use with the system C compiler (cc -O2 -shared -fPIC, no MuJoCo headers:
 * every mjData / mjModel array arrives as a pointer). Layout of the arguments:
 *   P: NP parameter rows of W doubles (order in PARAMS below / tyres._KERNEL_PARAMS)
 *   I: NI index rows of W ints (order in tyres._KERNEL_INDEX), then wheel_of_geom (ngeom)
 *   D: data pointers: sensordata, ctrl, act, xfrc_applied, site_xmat, gravity
 *   geom: contact geom pairs (ncon rows of 2 ints, rows geom_stride ints apart: mjContact.geom)
 */
#include <math.h>

enum { P_KSUSP, P_CSUSP, P_QSPRING, P_MUNSPRUNG, P_MUA, P_MUB, P_MUFLOOR, P_B, P_C, P_E, P_VLOW,
       P_DRIVEGAIN, P_BRAKEGAIN, P_CRR, P_INVKH, P_KH, P_CH, P_LONGSHARE, P_DRAGQ, P_RADIUS,
       P_NEGTRAIL, P_LOCKING, P_MUSLIDE, NP };
enum { I_VL, I_VT, I_Q, I_QD, I_CTRL, I_X, I_BRK, I_HOLD, I_KNUCKLE, I_SITE, NI };

static double clip(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

int crrl_tyres(int W, int ngeom, const double *P, const int *I, double **D, const int *geom, int ncon,
               int geom_stride, double inv_dt) {
  const double *sens = D[0], *gravity = D[5], *xmat = D[4];
  double *ctrl = D[1], *act = D[2], *xfrc = D[3];
  const int *wog = I + NI * W;
  double touch[64];
  if (W > 63) return -1;
  for (int w = 0; w <= W; w++) touch[w] = 0.0;
  for (int c = 0; c < ncon; c++) {
    for (int k = 0; k < 2; k++) {
      int g = geom[c * geom_stride + k];
      if (g >= 0 && g < ngeom) touch[wog[g]] = 1.0;
    }
  }
  const double gz = gravity[2];
#define PR(row) P[(row) * W + w]
#define IX(row) I[(row) * W + w]
  for (int w = 0; w < W; w++) {
    double vl = sens[IX(I_VL)], vt = sens[IX(I_VT)], q = sens[IX(I_Q)], qd = sens[IX(I_QD)];
    double fz = PR(P_KSUSP) * q + PR(P_CSUSP) * qd + (-PR(P_KSUSP) * PR(P_QSPRING) - PR(P_MUNSPRUNG) * gz);
    fz = fmax(fz, 0.0) * touch[w];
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
    double *o = xfrc + 6 * IX(I_KNUCKLE);
    double r = PR(P_RADIUS);
    o[0] = fx;
    o[1] = fy;
    o[2] = 0.0;
    o[3] = fy * r;
    o[4] = fx * -r;
    o[5] = flat * PR(P_NEGTRAIL);
  }
  return 0;
}
