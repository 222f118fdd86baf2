/* A lower bound in C for the compiled engine's default run (benchmarks/bench_core.py).
 *
 * The same arithmetic as npcs.rules for the paper's base scenario: the sum-of-sines delay of
 * each channel evaluated at the send time, the one-tick RLS, the window placed on the measured
 * RTT, the inputs already sent, the RK4 predictor closed by the LQR, the compensator (newest and
 * previous packet, hold), the exact plant and ideal steps, the ideal law and the RSS. What it
 * leaves out is what the default run does not need: loss, link rates, reordering (the default
 * delays never reorder, so two FIFOs stand in for the event heap), growing buffers (fixed
 * arrays sized to the run), the trace and every other metric.
 *
 * Input: a binary file of float64 written by the benchmark (see its `c_inputs`); output on
 * stdout: the RSS and the CPU time of the loop [s].
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

static double delay(const double *om, const double *ph, const double *am, int n, double base, double t) {
    double d = base;
    for (int i = 0; i < n; i++) d += am[i] * sin(om[i] * t + ph[i]);
    return d > 0.0 ? d : 0.0;
}

static void zoh(double t2, double dt, double *p12, double *p22, double *g1, double *g2) {
    double z = t2 * dt;
    if (fabs(z) < 1e-2) {
        *g2 = dt * (1 + z * (1 / 2.0 + z * (1 / 6.0 + z * (1 / 24.0 + z * (1 / 120.0 + z / 720.0)))));
        *g1 = dt * dt * (1 / 2.0 + z * (1 / 6.0 + z * (1 / 24.0 + z * (1 / 120.0 + z * (1 / 720.0 + z / 5040.0)))));
    } else {
        double em1 = expm1(z);
        *g2 = em1 / t2;
        *g1 = (em1 - z) / (t2 * t2);
    }
    *p12 = *g2;
    *p22 = exp(z);
}

static void rls(double *th, double *p, double f0, double f1, double f2, double z, double lam) {
    double pp0 = p[0] * f0 + p[1] * f1 + p[2] * f2;
    double pp1 = p[3] * f0 + p[4] * f1 + p[5] * f2;
    double pp2 = p[6] * f0 + p[7] * f1 + p[8] * f2;
    double den = lam + (f0 * pp0 + f1 * pp1 + f2 * pp2);
    double g[3] = {pp0 / den, pp1 / den, pp2 / den}, pp[3] = {pp0, pp1, pp2};
    double err = z - (f0 * th[0] + f1 * th[1] + f2 * th[2]);
    th[0] += g[0] * err;
    th[1] += g[1] * err;
    th[2] += g[2] * err;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) p[3 * i + j] = (p[3 * i + j] - g[i] * pp[j]) / lam;
    for (int i = 0; i < 3; i++)
        for (int j = i + 1; j < 3; j++) {
            double s = 0.5 * (p[3 * i + j] + p[3 * j + i]);
            p[3 * i + j] = s;
            p[3 * j + i] = s;
        }
}

int main(int argc, char **argv) {
    if (argc != 2) { fprintf(stderr, "usage: lower_bound INPUT\n"); return 2; }
    FILE *f = fopen(argv[1], "rb");
    if (!f) { perror(argv[1]); return 2; }
    double hdr[12];
    if (fread(hdr, 8, 12, f) != 12) return 2;
    long n = (long)hdr[0], H = (long)hdr[1], M = (long)hdr[2], ns = (long)hdr[3];
    double dt = hdr[4], k1 = hdr[5], k2 = hdr[6], lim = hdr[7], lam = hdr[8], p0 = hdr[9];
    double eval_start = hdr[10], base = hdr[11];
    long nref = n + H + M + 2;
    double *buf = malloc(sizeof(double) * (6 * ns + 2 * n + 6 * n + 2 * nref));
    size_t want = 6 * ns + 2 * n + 6 * n + 2 * nref;
    if (fread(buf, 8, want, f) != want) return 2;
    fclose(f);
    double *fb_om = buf, *fb_ph = fb_om + ns, *fb_am = fb_ph + ns;
    double *fw_om = fb_am + ns, *fw_ph = fw_om + ns, *fw_am = fw_ph + ns;
    double *noise = fw_am + ns, *coef = noise + 2 * n, *ref = coef + 6 * n;

    /* state packets in flight (FIFO): arrival time, tick; their samples by tick */
    double *s_arr = malloc(8 * n), *samp = malloc(8 * 4 * n);
    long *s_ans = malloc(8 * n), *s_arrtick = malloc(8 * n), *s_tick = malloc(8 * n);
    long s_head = 0, s_tail = 0;
    /* control packets in flight (FIFO) */
    double *c_arr = malloc(8 * n), *c_sent = malloc(8 * n), *c_vals = malloc(8 * M * n);
    long *c_ans = malloc(8 * n), *c_start = malloc(8 * n);
    long c_head = 0, c_tail = 0;
    double *timeline = calloc(n + 2 * H + 2 * M, 8); /* inputs already sent, by tick */
    double *out = malloc(8 * M);
    double th[3] = {1, 0, 0}, p[9] = {p0, 0, 0, 0, p0, 0, 0, 0, p0};
    double rtt = 0.0; long n_rtt = 0, newest_ans_seen = -1, newest_state = -1, plan_end = 0;
    double plan_last = 0.0; long half = M / 2;
    /* compensator */
    int has_new = 0, has_prev = 0; long cn_ans = -1, cn_start = 0, cn_arr = -1, pv_start = 0;
    double *cn_vals = malloc(8 * M), *pv_vals = malloc(8 * M);
    double x1 = 0, x2 = 0, xi1 = 0, xi2 = 0, y2_prev = 0, u_prev = 0, rss = 0; long n_eval = 0;

    struct timespec t0, t1;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t0);
    for (long k = 0; k < n; k++) {
        double t = k * dt;
        double y1 = x1 + noise[2 * k], y2 = x2 + noise[2 * k + 1];
        samp[4 * k] = y1; samp[4 * k + 1] = y2; samp[4 * k + 2] = y2_prev; samp[4 * k + 3] = u_prev;
        s_ans[s_tail] = has_new ? cn_ans : -1;
        s_arrtick[s_tail] = has_new ? cn_arr : -1;
        s_tick[s_tail] = k;
        s_arr[s_tail++] = t + delay(fb_om, fb_ph, fb_am, (int)ns, base, t);
        while (s_head < s_tail && s_arr[s_head] <= t) {
            double t_ev = s_arr[s_head];
            long m = s_tick[s_head], ans = s_ans[s_head], arr = s_arrtick[s_head];
            s_head++;
            if (ans > newest_ans_seen && arr >= ans) {
                newest_ans_seen = ans;
                n_rtt++;
                rtt = (double)(arr - ans);
            }
            if (m >= 1) {
                double z = (samp[4 * m + 1] - samp[4 * m + 2]) / dt;
                rls(th, p, samp[4 * m + 3], samp[4 * m + 2], 1.0, z, lam);
            }
            if (m <= newest_state) continue;
            newest_state = m;
            long a = m + (long)floor(rtt + 0.5), a_max = m + H - M + half;
            if (a > a_max) a = a_max;
            long s = a - half > m ? a - half : m, end = s + M;
            for (long j = (plan_end > m ? plan_end : m); j < a; j++) timeline[j] = plan_last;
            double p12, p22, g1, g2, t1_ = th[0], t2_ = th[1], t3_ = th[2];
            zoh(t2_, dt, &p12, &p22, &g1, &g2);
            double xx1 = samp[4 * m], xx2 = samp[4 * m + 1], h = 0.5 * dt;
            for (long j = m; j < end; j++) {
                double u = j < a ? timeline[j] : -(k1 * (xx1 - ref[2 * j]) + k2 * (xx2 - ref[2 * j + 1]));
                if (j >= s) out[j - s] = u;
                double d1 = xx2, e1 = t1_ * u + t2_ * xx2 + t3_;
                double a2 = xx2 + h * e1, d2 = a2, e2 = t1_ * u + t2_ * a2 + t3_;
                double b2 = xx2 + h * e2, d3 = b2, e3 = t1_ * u + t2_ * b2 + t3_;
                double c2 = xx2 + dt * e3, d4 = c2, e4 = t1_ * u + t2_ * c2 + t3_;
                xx1 = xx1 + (dt / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4);
                xx2 = xx2 + (dt / 6.0) * (e1 + 2.0 * e2 + 2.0 * e3 + e4);
            }
            for (long j = a; j < end; j++) timeline[j] = out[j - s];
            plan_end = end;
            plan_last = out[M - 1];
            c_ans[c_tail] = m; c_start[c_tail] = s; c_sent[c_tail] = t_ev;
            for (long j = 0; j < M; j++) c_vals[M * c_tail + j] = out[j];
            c_arr[c_tail++] = t_ev + delay(fw_om, fw_ph, fw_am, (int)ns, base, t_ev);
        }
        while (c_head < c_tail && c_arr[c_head] <= t) {
            if (!has_new || c_ans[c_head] > cn_ans) {
                if (has_new) { has_prev = 1; pv_start = cn_start; for (long j = 0; j < M; j++) pv_vals[j] = cn_vals[j]; }
                has_new = 1; cn_ans = c_ans[c_head]; cn_start = c_start[c_head]; cn_arr = k;
                for (long j = 0; j < M; j++) cn_vals[j] = c_vals[M * c_head + j];
            }
            c_head++;
        }
        double u = 0.0;
        if (has_new) {
            long idx = k - cn_start;
            if (idx < 0) u = (has_prev && k >= pv_start) ? pv_vals[(k - pv_start) < M - 1 ? k - pv_start : M - 1] : cn_vals[0];
            else u = idx < M ? cn_vals[idx] : cn_vals[M - 1];
        }
        if (u > lim) u = lim; else if (u < -lim) u = -lim;
        double yi1 = xi1 + noise[2 * k], yi2 = xi2 + noise[2 * k + 1];
        double ui = -((yi1 - ref[2 * k]) * k1 + (yi2 - ref[2 * k + 1]) * k2);
        if (ui > lim) ui = lim; else if (ui < -lim) ui = -lim;
        if (t >= eval_start - 1e-12) { double e = x1 - xi1; rss += e * e; n_eval++; }
        const double *c = coef + 6 * k;
        double w = c[4] * u + c[5], v = x2;
        x1 += c[0] * v + c[2] * w; x2 = c[1] * v + c[3] * w;
        w = c[4] * ui + c[5]; v = xi2;
        xi1 += c[0] * v + c[2] * w; xi2 = c[1] * v + c[3] * w;
        y2_prev = y2; u_prev = u;
    }
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t1);
    printf("%.17g %.9f\n", rss / n_eval, (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec));
    return 0;
}
