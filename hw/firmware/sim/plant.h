/* The Furuta pendulum plant of ctrlbox (ctrlbox/model/furuta.py), in C for the bench.
 * State x = (theta, alpha, theta_dot, alpha_dot), alpha = 0 hanging; input u, motor volts.
 * The parameters are ctrlbox.FurutaParams' fields, given on the bench's command line by
 * `ctrlbox emulate --mcu` (the one source of them is the Python side). */
#ifndef CTRLBOX_PLANT_H
#define CTRLBOX_PLANT_H

typedef struct {
    double g, Rm, km, Dr, Dp, Mp, Lp, Lr, Jr, Jp;
    double Cr, Cp, coulomb_speed; /* Coulomb friction, smooth: C tanh(w / coulomb_speed) */
} plant_params_t;

/* dx/dt at (x, u). */
void plant_xdot(const plant_params_t *p, const double x[4], double u, double dx[4]);
/* One classical RK4 step of h seconds at constant u, in place. */
void plant_rk4(const plant_params_t *p, double x[4], double u, double h);

#endif
