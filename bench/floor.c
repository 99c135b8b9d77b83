/* The machine's floor for a fixed-rate loop: a bare C loop to labd's deadlines, doing no work.
 *
 * Same pacing as labd's host pacer (labd/loop/pacers.py, HostPacer, with the [loop] defaults): deadlines
 * two periods after the start, then one period apart; sleep until spin_us before each (clock_nanosleep,
 * TIMER_ABSTIME), then spin on the clock; behind by more than a period, the next deadline is re-anchored
 * on the late wake-up instead of bursting through the missed ones; timer slack 1 ns; pinned to a CPU and
 * SCHED_FIFO (priority 50) where asked and permitted. A tick is late when it wakes more than half a period
 * after its deadline (labd's definition), so a stall counts the same here and in labd.
 *
 * usage: floor RATE_HZ SECONDS CPU(-1: none) FIFO(0/1) SPIN_US
 * prints one JSON line:
 *   {"ticks": N, "late_ticks": L, "lateness_p99_us": x, "lateness_max_us": y, "fifo": 0/1, "cpu": c}
 * Built by bench/speed.py with the system cc into a temporary directory at bench time.
 */
#define _GNU_SOURCE
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <time.h>

static int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int cmp64(const void *a, const void *b) {
    int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv) {
    if (argc != 6) {
        fprintf(stderr, "usage: floor RATE_HZ SECONDS CPU FIFO SPIN_US\n");
        return 2;
    }
    double rate = atof(argv[1]), seconds = atof(argv[2]);
    int cpu = atoi(argv[3]), fifo = atoi(argv[4]);
    int64_t spin_ns = (int64_t)(atof(argv[5]) * 1000.0);
    int64_t period = (int64_t)(1e9 / rate + 0.5);
    int64_t n = (int64_t)(seconds * rate + 0.5);
    int64_t *late_ns = malloc(sizeof(int64_t) * (size_t)n);
    if (!late_ns) return 1;
    prctl(PR_SET_TIMERSLACK, 1UL, 0, 0, 0);
    int pinned = -1, fifo_got = 0;
    if (cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(cpu, &set);
        if (sched_setaffinity(0, sizeof(set), &set) == 0) pinned = cpu;
    }
    if (fifo) {
        struct sched_param sp = {.sched_priority = 50};
        if (sched_setscheduler(0, SCHED_FIFO, &sp) == 0) fifo_got = 1;
    }
    int64_t deadline = now_ns() + 2 * period, late = 0, max_ns = 0;
    for (int64_t k = 0; k < n; k++) {
        int64_t wake = deadline - spin_ns;
        if (now_ns() < wake) {
            struct timespec ts = {.tv_sec = wake / 1000000000LL, .tv_nsec = wake % 1000000000LL};
            clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        }
        int64_t t;
        while ((t = now_ns()) < deadline) {
        }
        late_ns[k] = t - deadline;
        if (late_ns[k] > period / 2) late++;
        if (late_ns[k] > max_ns) max_ns = late_ns[k];
        /* behind by more than a period: re-anchor rather than burst (labd's HostPacer does the same, so
           a stall counts as the ticks it delays, not as every deadline it spans) */
        deadline = (late_ns[k] > period ? t : deadline) + period;
    }
    qsort(late_ns, (size_t)n, sizeof(int64_t), cmp64);
    printf("{\"ticks\": %lld, \"late_ticks\": %lld, \"lateness_p99_us\": %.1f, \"lateness_max_us\": %.1f, "
           "\"fifo\": %d, \"cpu\": %d}\n",
           (long long)n, (long long)late, late_ns[(n * 99) / 100] / 1000.0, max_ns / 1000.0, fifo_got, pinned);
    free(late_ns);
    return 0;
}
