/* The FMI call-sequence core: see fmi_core.h. */
#include "fmu_platform.h" /* first: its feature-test macro precedes every system header */

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "fmi_core.h"

FMU_LINKAGE const char *fmi_state_name(int fmi_version, unsigned state) {
    switch (state) {
    case FMI_INSTANTIATED: return "Instantiated";
    case FMI_INITIALIZATION_MODE: return "Initialization Mode";
    case FMI_EVENT_MODE: return "Event Mode";
    case FMI_CONTINUOUS_TIME_MODE: return "Continuous-Time Mode";
    case FMI_STEP_MODE: return fmi_version >= 3 ? "Step Mode" : "Step Complete";
    case FMI_TERMINATED: return "Terminated";
    case FMI_ERROR_STATE: return "Error";
    case FMI_CONFIGURATION_MODE: return "Configuration Mode";
    }
    return "?";
}

FMU_LINKAGE int fmi_is_valid_state(unsigned state) {
    return state != 0 && (state & (state - 1)) == 0 && (state & FMI_ANY_STATE) == state;
}

FMU_LINKAGE const char *fmi_type_name(FmiType type) {
    return type == FMI_MODEL_EXCHANGE ? "Model Exchange" : "Co-Simulation";
}

FMU_LINKAGE void fmi_core_init(FmiCore *core, int fmi_version, FmiType type, const char *name, size_t n_categories,
                               const char *const *category_names, int log_calls, int logging_on,
                               void *(*allocate)(size_t, size_t), void (*release)(void *)) {
    core->fmi_version = fmi_version;
    core->type = type;
    core->state = FMI_INSTANTIATED;
    core->name = name;
    core->n_categories = n_categories < FMI_MAX_LOG_CATEGORIES ? n_categories : FMI_MAX_LOG_CATEGORIES;
    core->category_names = category_names;
    for (size_t i = 0; i < FMI_MAX_LOG_CATEGORIES; i++) core->category_enabled[i] = logging_on ? 1 : 0;
    core->log_calls = log_calls;
    core->allocate = allocate;
    core->release = release;
    core->time = core->start_time = 0.0;
    core->stop_time_defined = 0;
    core->stop_time = 0.0;
    core->discard_pending = 0;
    core->discarded_end = 0.0;
}

/* ---------------------------------------------------------------------------
 * logging
 * ------------------------------------------------------------------------ */
/* FMI 2.0's logger is printf-like and some importers hand the message on
 * without formatting it: so the text goes in as the format with every '%'
 * doubled, and prints verbatim either way. FMI 3.0's takes plain text. */
static void deliver(int fmi_version, FmiLogger2 logger2, FmiLogger3 logger3, void *environment, const char *name,
                    FmiStatus status, const char *category, const char *text, void *(*allocate)(size_t, size_t),
                    void (*release)(void *)) {
    char escaped_buffer[2048];
    char *escaped = escaped_buffer;
    size_t length, j = 0;
    if (fmi_version >= 3) {
        if (logger3 != NULL) logger3(environment, (int)status, category, text);
        return;
    }
    if (logger2 == NULL) return;
    length = strlen(text);
    if (2 * length + 1 > sizeof escaped_buffer) {
        escaped = allocate != NULL ? allocate(2 * length + 1, 1) : NULL;
        if (escaped == NULL) { /* out of memory: the message is cut */
            escaped = escaped_buffer;
            length = (sizeof escaped_buffer - 1) / 2;
        }
    }
    for (size_t i = 0; i < length; i++) {
        if (text[i] == '%') escaped[j++] = '%';
        escaped[j++] = text[i];
    }
    escaped[j] = '\0';
    logger2(environment, name ? name : "?", (int)status, category, escaped);
    if (escaped != escaped_buffer) release(escaped);
}

/* The text is sized by a first vsnprintf pass, so long messages are not cut
 * (a stack buffer serves the common case). */
static void format_and_deliver(int fmi_version, FmiLogger2 logger2, FmiLogger3 logger3, void *environment,
                               const char *name, FmiStatus status, const char *category,
                               void *(*allocate)(size_t, size_t), void (*release)(void *), const char *format,
                               va_list args) {
    char buffer[1024];
    char *text = buffer;
    int length;
    va_list copy;
    if (logger2 == NULL && logger3 == NULL) return;
    va_copy(copy, args);
    length = vsnprintf(buffer, sizeof buffer, format, copy);
    va_end(copy);
    if (length < 0) return;
    if ((size_t)length >= sizeof buffer && allocate != NULL && release != NULL) {
        text = allocate((size_t)length + 1, 1);
        if (text == NULL) text = buffer; /* out of memory: the message is cut */
        else vsnprintf(text, (size_t)length + 1, format, args);
    }
    deliver(fmi_version, logger2, logger3, environment, name, status, category, text, allocate, release);
    if (text != buffer) release(text);
}

static int category_active(const FmiCore *core, int category) {
    if (category >= 0) return (size_t)category < core->n_categories && core->category_enabled[category];
    for (size_t i = 0; i < core->n_categories; i++)
        if (core->category_enabled[i]) return 1;
    return 0;
}

static const char *category_name(const FmiCore *core, int category) {
    return category >= 0 && (size_t)category < core->n_categories ? core->category_names[category] : "logAll";
}

FMU_LINKAGE int fmi_category_index(const FmiCore *core, const char *name) {
    for (size_t i = 0; name != NULL && i < core->n_categories; i++)
        if (strcmp(name, core->category_names[i]) == 0) return (int)i;
    return -1;
}

FMU_LINKAGE int fmi_error_category(const FmiCore *core) { return fmi_category_index(core, "logStatusError"); }

FMU_LINKAGE void fmi_log_va(const FmiCore *core, FmiStatus status, int category, const char *format, va_list args) {
    if (core == NULL) return;
    if (status < FMI_DISCARD && !category_active(core, category)) return;
    format_and_deliver(core->fmi_version, core->logger2, core->logger3, core->logger_environment, core->name,
                       status, category_name(core, category), core->allocate, core->release, format, args);
}

FMU_LINKAGE void fmi_log(const FmiCore *core, FmiStatus status, int category, const char *format, ...) {
    va_list args;
    va_start(args, format);
    fmi_log_va(core, status, category, format, args);
    va_end(args);
}

FMU_LINKAGE void fmi_log_text(const FmiCore *core, FmiStatus status, const char *category, const char *text) {
    const int index = fmi_category_index(core, category);
    if (core == NULL) return;
    if (status < FMI_DISCARD && !category_active(core, index)) return;
    deliver(core->fmi_version, core->logger2, core->logger3, core->logger_environment, core->name, status,
            category && category[0] ? category : "logAll", text ? text : "", core->allocate, core->release);
}

FMU_LINKAGE void fmi_log_without_instance(int fmi_version, FmiLogger2 logger2, FmiLogger3 logger3,
                                          void *environment, const char *name, const char *format, ...) {
    va_list args;
    va_start(args, format);
    /* no allocator is known yet: long messages are cut at the stack buffer */
    format_and_deliver(fmi_version, logger2, logger3, environment, name, FMI_ERROR, "logStatusError", NULL, NULL,
                       format, args);
    va_end(args);
}

FMU_LINKAGE FmiStatus fmi_reject(FmiCore *core, const char *format, ...) {
    va_list args;
    va_start(args, format);
    fmi_log_va(core, FMI_ERROR, fmi_error_category(core), format, args);
    va_end(args);
    return FMI_ERROR;
}

FMU_LINKAGE FmiStatus fmi_fail(FmiCore *core, const char *format, ...) {
    va_list args;
    va_start(args, format);
    fmi_log_va(core, FMI_ERROR, fmi_error_category(core), format, args);
    va_end(args);
    core->state = FMI_ERROR_STATE;
    return FMI_ERROR;
}

FMU_LINKAGE int fmi_call_allowed(FmiCore *core, const char *function, FmiType required_type,
                                 unsigned allowed_states) {
    if (core == NULL) return 0; /* nobody to log to */
    if (core->log_calls >= 0 && category_active(core, core->log_calls))
        deliver(core->fmi_version, core->logger2, core->logger3, core->logger_environment, core->name, FMI_OK,
                category_name(core, core->log_calls), function, core->allocate, core->release);
    if (required_type != FMI_ANY_TYPE && core->type != required_type) {
        fmi_reject(core, "%s: only available for %s", function, fmi_type_name(required_type));
        return 0;
    }
    if (!(core->state & allowed_states)) {
        fmi_reject(core, "%s: not allowed in state %s", function, fmi_state_name(core->fmi_version, core->state));
        return 0;
    }
    return 1;
}

/* All categories (none listed) or the listed ones are switched to logging_on;
 * "logAll" names all of them unless the FMU has a category of that name. */
FMU_LINKAGE FmiStatus fmi_set_debug_logging(FmiCore *core, const char *function, int logging_on, size_t n,
                                            const char *const categories[]) {
    int enabled[FMI_MAX_LOG_CATEGORIES];
    memcpy(enabled, core->category_enabled, sizeof enabled);
    if (n > 0 && categories == NULL) return fmi_reject(core, "%s: argument categories is NULL", function);
    if (n == 0)
        for (size_t i = 0; i < core->n_categories; i++) enabled[i] = logging_on ? 1 : 0;
    for (size_t j = 0; j < n; j++) {
        const int index = fmi_category_index(core, categories[j]);
        if (categories[j] == NULL) return fmi_reject(core, "%s: category %zu is NULL", function, j);
        if (index >= 0) {
            enabled[index] = logging_on ? 1 : 0;
        } else if (strcmp(categories[j], "logAll") == 0) {
            for (size_t i = 0; i < core->n_categories; i++) enabled[i] = logging_on ? 1 : 0;
        } else {
            return fmi_reject(core, "%s: unknown log category \"%s\"", function, categories[j]);
        }
    }
    memcpy(core->category_enabled, enabled, sizeof enabled);
    return FMI_OK;
}

/* ---------------------------------------------------------------------------
 * time line
 * ------------------------------------------------------------------------ */
FMU_LINKAGE int fmi_same_time(double a, double b) { return fabs(a - b) <= 1e-9 * fmax(1.0, fabs(b)); }

FMU_LINKAGE FmiStatus fmi_setup_experiment(FmiCore *core, const char *function, double start_time,
                                           int stop_time_defined, double stop_time) {
    if (!isfinite(start_time)) return fmi_reject(core, "%s: startTime = %g is not finite", function, start_time);
    if (stop_time_defined && !(stop_time >= start_time))
        return fmi_reject(core, "%s: stopTime = %g is before startTime = %g", function, stop_time, start_time);
    core->time = core->start_time = start_time;
    core->discard_pending = 0;
    core->stop_time_defined = stop_time_defined ? 1 : 0;
    core->stop_time = stop_time_defined ? stop_time : 0.0;
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmi_check_step(FmiCore *core, const char *function, double t, double h) {
    if (!isfinite(h) || !(h > 0.0))
        return fmi_reject(core, "%s: communicationStepSize = %g must be > 0", function, h);
    if (!isfinite(t) ||
        !(fmi_same_time(t, core->time) || (core->discard_pending && fmi_same_time(t, core->discarded_end))))
        return fmi_reject(core, "%s: currentCommunicationPoint = %.17g but the FMU is at t = %.17g", function, t,
                          core->time);
    if (!isfinite(t + h)) return fmi_reject(core, "%s: t + h = %g is not finite", function, t + h);
    if (core->stop_time_defined && t + h > core->stop_time + 1e-9 * fmax(1.0, fabs(core->stop_time)))
        return fmi_reject(core, "%s: step to t = %.17g goes past stopTime = %.17g", function, t + h,
                          core->stop_time);
    return FMI_OK;
}

/* A Discard: the FMU held its outputs and kept its state, so the last
 * successful time stays t (a retry from t, or going on from t + h, is accepted). */
FMU_LINKAGE void fmi_step_done(FmiCore *core, double t, double h, FmiStatus status) {
    core->discard_pending = status == FMI_DISCARD;
    core->discarded_end = t + h;
    if (status <= FMI_WARNING) core->time = t + h;
    else if (status == FMI_DISCARD) core->time = t;
}
