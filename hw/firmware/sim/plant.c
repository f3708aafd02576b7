/* The equations of motion as ctrlbox/model/furuta.py writes them (docs/architecture.md, "Plant"). */
#include "plant.h"

#include <math.h>

void plant_xdot(const plant_params_t *p, const double x[4], double u, double dx[4]) {
    double c0 = p->Jr + p->Mp * p->Lr * p->Lr;
    double c1 = p->Mp * p->Lp * p->Lp / 4.0;
    double c2 = p->Mp * p->Lp * p->Lr / 2.0;
    double c3 = p->Jp + c1;
    double c4 = p->Mp * p->Lp * p->g / 2.0;
    double alpha = x[1], theta_dot = x[2], alpha_dot = x[3];
    double sa = sin(alpha), ca = cos(alpha);
    double a = c0 + c1 * sa * sa;
    double b = c2 * ca;
    double c = c3;
    double d = a * c - b * b;
    double tau = p->km * (u - p->km * theta_dot) / p->Rm;
    double sin_2a = 2.0 * sa * ca;
    double X = tau - p->Dr * theta_dot - (c1 * sin_2a * theta_dot * alpha_dot - c2 * sa * alpha_dot * alpha_dot);
    double Y = -p->Dp * alpha_dot - (-0.5 * c1 * sin_2a * theta_dot * theta_dot + c4 * sa);
    if (p->Cr != 0.0)
        X -= p->Cr * tanh(theta_dot / p->coulomb_speed);
    if (p->Cp != 0.0)
        Y -= p->Cp * tanh(alpha_dot / p->coulomb_speed);
    dx[0] = theta_dot;
    dx[1] = alpha_dot;
    dx[2] = (c * X - b * Y) / d;
    dx[3] = (a * Y - b * X) / d;
}

void plant_rk4(const plant_params_t *p, double x[4], double u, double h) {
    double k1[4], k2[4], k3[4], k4[4], t[4];
    plant_xdot(p, x, u, k1);
    for (int i = 0; i < 4; i++)
        t[i] = x[i] + 0.5 * h * k1[i];
    plant_xdot(p, t, u, k2);
    for (int i = 0; i < 4; i++)
        t[i] = x[i] + 0.5 * h * k2[i];
    plant_xdot(p, t, u, k3);
    for (int i = 0; i < 4; i++)
        t[i] = x[i] + h * k3[i];
    plant_xdot(p, t, u, k4);
    for (int i = 0; i < 4; i++)
        x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
}
