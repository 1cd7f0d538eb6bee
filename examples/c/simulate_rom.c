/*
 * Integrate an exported L-LNN ROM in plain C: fixed-step RK4 of ode(x, u) under
 * the harmonic force u_i(t) = F_i sin(omega t), printing the decoded motion.
 *
 *   simulate_rom DT STEPS OMEGA q0_1..q0_n qdot0_1..qdot0_n F_1..F_n
 *
 * The physical initial state is lifted to the latent state x = [z; zdot] with
 * lift(q, qdot), every step is RK4 on ode(x, u) with the force evaluated at the
 * stage times, and each line of output is "t q_1..q_n qdot_1..qdot_n" from
 * output(x). Only the generated rom.c / rom.h (CasADi's calling convention) and
 * libm are needed: no CasADi, no torch.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "rom.h"

typedef int (*rom_eval)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);
typedef int (*rom_work)(casadi_int *, casadi_int *, casadi_int *, casadi_int *);

/* Work vectors; arg and res are also scratch space for nested calls. */
static const casadi_real **arg;
static casadi_real **res;
static casadi_int *iw;
static casadi_real *w;

/* One call of a generated function with (up to) two inputs and one output. */
static void call(rom_eval f, const casadi_real *a, const casadi_real *b, casadi_real *out) {
  arg[0] = a;
  arg[1] = b;
  res[0] = out;
  if (f(arg, res, iw, w, 0)) {
    fprintf(stderr, "simulate_rom: evaluation failed\n");
    exit(1);
  }
}

/* Allocate work vectors large enough for every function used. */
static void allocate(const rom_work *works, int count) {
  casadi_int n_arg, n_res, n_iw, n_w, max_arg = 2, max_res = 1, max_iw = 1, max_w = 1;
  for (int i = 0; i < count; ++i) {
    works[i](&n_arg, &n_res, &n_iw, &n_w);
    if (n_arg > max_arg) max_arg = n_arg;
    if (n_res > max_res) max_res = n_res;
    if (n_iw > max_iw) max_iw = n_iw;
    if (n_w > max_w) max_w = n_w;
  }
  arg = malloc(sizeof(casadi_real *) * max_arg);
  res = malloc(sizeof(casadi_real *) * max_res);
  iw = malloc(sizeof(casadi_int) * max_iw);
  w = malloc(sizeof(casadi_real) * max_w);
}

static void force(double t, double omega, const double *F, int n, double *u) {
  for (int i = 0; i < n; ++i) u[i] = F[i] * sin(omega * t);
}

int main(int argc, char **argv) {
  const int n = (int)encode_sparsity_in(0)[0];  /* physical coordinates */
  const int m = (int)encode_sparsity_out(0)[0]; /* latent coordinates */
  if (argc != 4 + 3 * n) {
    fprintf(stderr, "usage: %s DT STEPS OMEGA q0[%d] qdot0[%d] F[%d]\n", argv[0], n, n, n);
    return 2;
  }
  const double dt = atof(argv[1]), omega = atof(argv[3]);
  const long steps = atol(argv[2]);
  double *q0 = malloc(sizeof(double) * 3 * n), *F = q0 + 2 * n;
  for (int i = 0; i < 3 * n; ++i) q0[i] = atof(argv[4 + i]);

  const rom_work works[] = {lift_work, ode_work, output_work};
  allocate(works, 3);
  const int nx = 2 * m;
  double *x = malloc(sizeof(double) * (6 * nx + 3 * n));
  double *k1 = x + nx, *k2 = k1 + nx, *k3 = k2 + nx, *k4 = k3 + nx, *tmp = k4 + nx;
  double *u = tmp + nx, *y = u + n;

  call(lift, q0, q0 + n, x);
  for (long s = 0; s <= steps; ++s) {
    const double t = s * dt;
    call(output, x, NULL, y);
    printf("%.17g", t);
    for (int i = 0; i < 2 * n; ++i) printf(" %.17g", y[i]);
    printf("\n");
    if (s == steps) break;
    force(t, omega, F, n, u);
    call(ode, x, u, k1);
    force(t + dt / 2, omega, F, n, u);
    for (int i = 0; i < nx; ++i) tmp[i] = x[i] + dt / 2 * k1[i];
    call(ode, tmp, u, k2);
    for (int i = 0; i < nx; ++i) tmp[i] = x[i] + dt / 2 * k2[i];
    call(ode, tmp, u, k3);
    force(t + dt, omega, F, n, u);
    for (int i = 0; i < nx; ++i) tmp[i] = x[i] + dt * k3[i];
    call(ode, tmp, u, k4);
    for (int i = 0; i < nx; ++i) x[i] += dt / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]);
  }
  return 0;
}
