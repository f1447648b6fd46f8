openapi: 3.1.0
info:
  title: dsse
  description: 'Three-phase distribution system state estimation. Post a snapshot of measurements (PMU

    phasors, smart-meter and pseudo load powers, zero injections) for a feeder; the answer is

    the voltage phasor of every bus and phase, estimated by a pruned physics-aware neural

    network (P2N2) and, where the snapshot makes the feeder observable, by weighted least

    squares (WLS) started from it.


    Every error is `{"error": {"code", "message", "details": [...]}}` with a 4xx status.

    With `DSSE_API_TOKEN` set, every `/v1` call needs `Authorization: Bearer <token>`.

    '
  version: 0.1.0
paths:
  /v1/feeders/{feeder}/estimate:
    post:
      tags:
      - estimate
      summary: Estimate every node's voltage from a snapshot
      description: Estimate one snapshot; the answer is what ``dsse estimate`` prints.
      operationId: estimate_v1_feeders__feeder__estimate_post
      security:
      - HTTPBearer: []
      parameters:
      - name: feeder
        in: path
        required: true
        schema:
          type: string
          maxLength: 200
          description: Feeder name, e.g. ieee123.
          title: Feeder
        description: Feeder name, e.g. ieee123.
      - name: method
        in: query
        required: false
        schema:
          anyOf:
          - enum:
            - auto
            - p2n2
            - wls
            type: string
          - type: 'null'
          description: 'Estimator: auto (P2N2, then WLS where observable), p2n2 or wls. When the body
            names one too, they must agree.'
          title: Method
        description: 'Estimator: auto (P2N2, then WLS where observable), p2n2 or wls. When the body names
          one too, they must agree.'
      responses:
        '200':
          description: The estimate.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/EstimateOut'
        '400':
          description: The body is not JSON, or a header is malformed.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '401':
          description: Missing or wrong bearer token (when the server sets DSSE_API_TOKEN).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '404':
          description: No such feeder.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '413':
          description: The body is larger than DSSE_MAX_BODY_BYTES.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '415':
          description: The body is not declared as application/json.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '422':
          description: The request or its measurements cannot be used (every problem named), or the snapshot
            cannot be estimated by the method asked for (e.g. not observable).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '503':
          description: 'The feeder (or the service) is not ready (code feeder_unavailable), or the service
            is at capacity (code overloaded: the estimation queue, DSSE_MAX_QUEUE, is full; send again
            after Retry-After seconds).'
          headers:
            Retry-After:
              description: 'With code overloaded: seconds to wait before sending again.'
              schema:
                type: integer
                minimum: 1
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
      requestBody:
        required: true
        description: A measurement snapshot (what `dsse snapshot` prints).
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/SnapshotIn'
  /v1/feeders/{feeder}/estimate/batch:
    post:
      tags:
      - estimate
      summary: Estimate many snapshots in one call
      description: 'Estimate many snapshots: P2N2 in one inference, WLS through its batch path.'
      operationId: estimate_batch_v1_feeders__feeder__estimate_batch_post
      security:
      - HTTPBearer: []
      parameters:
      - name: feeder
        in: path
        required: true
        schema:
          type: string
          maxLength: 200
          description: Feeder name, e.g. ieee123.
          title: Feeder
        description: Feeder name, e.g. ieee123.
      - name: method
        in: query
        required: false
        schema:
          anyOf:
          - enum:
            - auto
            - p2n2
            - wls
            type: string
          - type: 'null'
          description: 'Estimator: auto (P2N2, then WLS where observable), p2n2 or wls. When the body
            names one too, they must agree.'
          title: Method
        description: 'Estimator: auto (P2N2, then WLS where observable), p2n2 or wls. When the body names
          one too, they must agree.'
      responses:
        '200':
          description: 'The estimates, in order: a list of estimates for snapshots, columns for a columnar
            batch.'
          content:
            application/json:
              schema:
                anyOf:
                - $ref: '#/components/schemas/BatchOut'
                - $ref: '#/components/schemas/ColumnarBatchOut'
                title: Response 200 Estimate Batch V1 Feeders  Feeder  Estimate Batch Post
        '400':
          description: The body is not JSON, or a header is malformed.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '401':
          description: Missing or wrong bearer token (when the server sets DSSE_API_TOKEN).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '404':
          description: No such feeder.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '413':
          description: The body is larger than DSSE_MAX_BODY_BYTES.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '415':
          description: The body is not declared as application/json.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '422':
          description: The request or its measurements cannot be used (every problem named), or the snapshot
            cannot be estimated by the method asked for (e.g. not observable).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '503':
          description: 'The feeder (or the service) is not ready (code feeder_unavailable), or the service
            is at capacity (code overloaded: the estimation queue, DSSE_MAX_QUEUE, is full; send again
            after Retry-After seconds).'
          headers:
            Retry-After:
              description: 'With code overloaded: seconds to wait before sending again.'
              schema:
                type: integer
                minimum: 1
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
      requestBody:
        required: true
        description: 'Snapshots of this feeder, each answered as a single call would answer it; or the
          columnar form: the measurements described once (`layout`) and one row of numbers per snapshot
          (`values`, optional `sigmas`), answered in columns. All are answered or none (422 naming each
          failing snapshot or row).'
        content:
          application/json:
            schema:
              oneOf:
              - $ref: '#/components/schemas/BatchIn'
              - $ref: '#/components/schemas/ColumnarBatchIn'
  /v1/feeders:
    get:
      tags:
      - feeders
      summary: The feeders served
      description: Every feeder folder found, available or not (with the reason).
      operationId: list_feeders_v1_feeders_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/FeederList'
        '401':
          description: Missing or wrong bearer token (when the server sets DSSE_API_TOKEN).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '503':
          description: 'The feeder (or the service) is not ready (code feeder_unavailable), or the service
            is at capacity (code overloaded: the estimation queue, DSSE_MAX_QUEUE, is full; send again
            after Retry-After seconds).'
          headers:
            Retry-After:
              description: 'With code overloaded: seconds to wait before sending again.'
              schema:
                type: integer
                minimum: 1.0
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
      security:
      - HTTPBearer: []
  /v1/feeders/{feeder}:
    get:
      tags:
      - feeders
      summary: A feeder's buses, nodes, PMUs and measurement plan
      description: 'Describe what a snapshot for this feeder may hold.


        Every measurement of the model''s plan, with its kind, bus, phase and default accuracy.'
      operationId: get_feeder_v1_feeders__feeder__get
      security:
      - HTTPBearer: []
      parameters:
      - name: feeder
        in: path
        required: true
        schema:
          type: string
          maxLength: 200
          description: Feeder name, e.g. ieee123.
          title: Feeder
        description: Feeder name, e.g. ieee123.
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/FeederDetail'
        '401':
          description: Missing or wrong bearer token (when the server sets DSSE_API_TOKEN).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '404':
          description: No such feeder.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '422':
          description: The request or its measurements cannot be used (every problem named), or the snapshot
            cannot be estimated by the method asked for (e.g. not observable).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
        '503':
          description: 'The feeder (or the service) is not ready (code feeder_unavailable), or the service
            is at capacity (code overloaded: the estimation queue, DSSE_MAX_QUEUE, is full; send again
            after Retry-After seconds).'
          headers:
            Retry-After:
              description: 'With code overloaded: seconds to wait before sending again.'
              schema:
                type: integer
                minimum: 1
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorOut'
  /healthz:
    get:
      tags:
      - operations
      summary: Liveness
      description: The process answers.
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
  /readyz:
    get:
      tags:
      - operations
      summary: Readiness
      description: 'Ready when at least one feeder can be estimated.


        Unavailable feeders are listed with their reasons either way.'
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Readiness'
        '503':
          description: No feeder can be estimated (yet); the reasons say why.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Readiness'
  /metrics:
    get:
      tags:
      - operations
      summary: Prometheus metrics
      description: 'Metrics in the Prometheus text format.


        Request and estimation latencies, auto choices, fallbacks, unobservable snapshots and

        bad data removed.'
      operationId: metrics_metrics_get
      responses:
        '200':
          description: Prometheus text format.
          content:
            text/plain:
              schema:
                type: string
components:
  schemas:
    BatchOut:
      properties:
        feeder:
          type: string
          title: Feeder
        estimates:
          items:
            $ref: '#/components/schemas/EstimateOut'
          type: array
          title: Estimates
        elapsed_ms:
          type: number
          title: Elapsed Ms
      type: object
      required:
      - feeder
      - estimates
      - elapsed_ms
      title: BatchOut
      description: The estimates of a batch, in the order of its snapshots.
    ColumnarBatchOut:
      properties:
        feeder:
          type: string
          title: Feeder
        nodes:
          items:
            $ref: '#/components/schemas/NodeOut'
          type: array
          title: Nodes
        method_used:
          items:
            type: string
            enum:
            - p2n2
            - wls
            - p2n2+wls
          type: array
          title: Method Used
        observable:
          items:
            anyOf:
            - type: boolean
            - type: 'null'
          type: array
          title: Observable
        reason:
          items:
            type: string
          type: array
          title: Reason
        vm_pu:
          items:
            items:
              anyOf:
              - type: number
              - type: 'null'
            type: array
          type: array
          title: Vm Pu
        va_deg:
          items:
            items:
              anyOf:
              - type: number
              - type: 'null'
            type: array
          type: array
          title: Va Deg
        sigma_vm_pu:
          items:
            anyOf:
            - items:
                anyOf:
                - type: number
                - type: 'null'
              type: array
            - type: 'null'
          type: array
          title: Sigma Vm Pu
        sigma_va_deg:
          items:
            anyOf:
            - items:
                anyOf:
                - type: number
                - type: 'null'
              type: array
            - type: 'null'
          type: array
          title: Sigma Va Deg
        wls:
          items:
            anyOf:
            - $ref: '#/components/schemas/WlsOut'
            - type: 'null'
          type: array
          title: Wls
        model:
          items:
            anyOf:
            - $ref: '#/components/schemas/ModelOut'
            - type: 'null'
          type: array
          title: Model
        imputed:
          items:
            items:
              type: string
            type: array
          type: array
          title: Imputed
        ignored:
          items:
            items:
              type: string
            type: array
          type: array
          title: Ignored
        warnings:
          items:
            items:
              $ref: '#/components/schemas/WarningOut'
            type: array
          type: array
          title: Warnings
        elapsed_ms:
          type: number
          title: Elapsed Ms
      type: object
      required:
      - feeder
      - nodes
      - method_used
      - observable
      - reason
      - vm_pu
      - va_deg
      - sigma_vm_pu
      - sigma_va_deg
      - wls
      - model
      - imputed
      - ignored
      - warnings
      - elapsed_ms
      title: ColumnarBatchOut
      description: 'The estimates of a columnar batch: one entry per row in every list.


        Row ``k`` of each list is what the single estimate of snapshot ``k`` gives; the

        voltages are matrices (rows: snapshots, columns: ``nodes``).'
    ErrorDetail:
      properties:
        code:
          type: string
          title: Code
          description: Stable machine-readable code, e.g. invalid_measurement.
        message:
          type: string
          title: Message
        details:
          items:
            type: string
          type: array
          title: Details
          description: 'One line per problem (for not_observable: the nodes).'
      type: object
      required:
      - code
      - message
      - details
      title: ErrorDetail
      description: What went wrong.
    ErrorOut:
      properties:
        error:
          $ref: '#/components/schemas/ErrorDetail'
      type: object
      required:
      - error
      title: ErrorOut
      description: Every 4xx and 5xx answer.
    EstimateOut:
      properties:
        feeder:
          type: string
          title: Feeder
        method_used:
          type: string
          enum:
          - p2n2
          - wls
          - p2n2+wls
          title: Method Used
          description: 'p2n2+wls: auto combined both node by node by inverse variance.'
        observable:
          anyOf:
          - type: boolean
          - type: 'null'
          title: Observable
          description: Whether the snapshot made the feeder observable; null where not checked (p2n2 asked
            for).
        reason:
          type: string
          title: Reason
          description: Why this method answered.
        voltages:
          items:
            $ref: '#/components/schemas/VoltageOut'
          type: array
          title: Voltages
        wls:
          anyOf:
          - $ref: '#/components/schemas/WlsOut'
          - type: 'null'
        model:
          anyOf:
          - $ref: '#/components/schemas/ModelOut'
          - type: 'null'
        imputed:
          items:
            type: string
          type: array
          title: Imputed
          description: Model inputs missing from the snapshot, filled with their training defaults.
        ignored:
          items:
            type: string
          type: array
          title: Ignored
          description: Measurements the model does not use.
        warnings:
          items:
            $ref: '#/components/schemas/WarningOut'
          type: array
          title: Warnings
          description: What limits this answer's trust; an answer without sigmas always has one.
        elapsed_ms:
          type: number
          title: Elapsed Ms
      type: object
      required:
      - feeder
      - method_used
      - observable
      - reason
      - voltages
      - wls
      - model
      - imputed
      - ignored
      - warnings
      - elapsed_ms
      title: EstimateOut
      description: Every node's voltage phasor and how it was obtained (same as ``dsse estimate``).
    FeederDetail:
      properties:
        name:
          type: string
          title: Name
        available:
          type: boolean
          title: Available
        methods:
          items:
            type: string
            enum:
            - auto
            - p2n2
            - wls
          type: array
          title: Methods
        reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Reason
          description: Why it is unavailable or lacks a method.
        buses:
          items:
            type: string
          type: array
          title: Buses
        nodes:
          items:
            type: string
          type: array
          title: Nodes
        source_bus:
          type: string
          title: Source Bus
        pmus:
          items:
            $ref: '#/components/schemas/PmuOut'
          type: array
          title: Pmus
        model:
          anyOf:
          - $ref: '#/components/schemas/ModelOut'
          - type: 'null'
        scenario:
          anyOf:
          - type: string
          - type: 'null'
          title: Scenario
          description: Scenario of the plan (the model's).
        measurement_plan:
          items:
            $ref: '#/components/schemas/PlannedMeasurementOut'
          type: array
          title: Measurement Plan
      type: object
      required:
      - name
      - available
      - methods
      - reason
      - buses
      - nodes
      - source_bus
      - pmus
      - model
      - scenario
      - measurement_plan
      title: FeederDetail
      description: A feeder's buses, nodes, PMUs and measurement plan.
    FeederList:
      properties:
        feeders:
          items:
            $ref: '#/components/schemas/FeederStatus'
          type: array
          title: Feeders
      type: object
      required:
      - feeders
      title: FeederList
      description: The feeders served.
    FeederStatus:
      properties:
        name:
          type: string
          title: Name
        available:
          type: boolean
          title: Available
        methods:
          items:
            type: string
            enum:
            - auto
            - p2n2
            - wls
          type: array
          title: Methods
        reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Reason
          description: Why it is unavailable or lacks a method.
      type: object
      required:
      - name
      - available
      - methods
      - reason
      title: FeederStatus
      description: A feeder and what it can be asked.
    Health:
      properties:
        status:
          type: string
          const: ok
          title: Status
      type: object
      required:
      - status
      title: Health
      description: Liveness.
    ModelOut:
      properties:
        arch:
          type: string
          title: Arch
        version:
          anyOf:
          - type: string
          - type: integer
          - type: 'null'
          title: Version
        sha256:
          type: string
          title: Sha256
        scenario:
          type: string
          title: Scenario
        plans:
          anyOf:
          - items:
              type: string
            type: array
          - type: 'null'
          title: Plans
          description: 'Where the feeder has a model per measurement plan: every plan served.'
        choice:
          anyOf:
          - type: string
          - type: 'null'
          title: Choice
          description: 'Where the feeder has a model per plan: why this one answered the snapshot.'
      type: object
      required:
      - arch
      - version
      - sha256
      - scenario
      title: ModelOut
      description: The neural model's identity.
    NodeOut:
      properties:
        bus:
          type: string
          title: Bus
        phase:
          type: string
          enum:
          - a
          - b
          - c
          title: Phase
      type: object
      required:
      - bus
      - phase
      title: NodeOut
      description: 'A node: bus and phase.'
    PlannedMeasurementOut:
      properties:
        id:
          type: string
          title: Id
        type:
          type: string
          title: Type
        bus:
          type: string
          title: Bus
        phase:
          anyOf:
          - type: string
            enum:
            - a
            - b
            - c
          - type: 'null'
          title: Phase
        load:
          anyOf:
          - type: string
          - type: 'null'
          title: Load
        element:
          anyOf:
          - type: string
          - type: 'null'
          title: Element
        source:
          anyOf:
          - type: string
          - type: 'null'
          title: Source
        channels:
          items:
            type: string
          type: array
          title: Channels
        rel_sigma:
          type: number
          title: Rel Sigma
        angle_sigma_deg:
          anyOf:
          - type: number
          - type: 'null'
          title: Angle Sigma Deg
      additionalProperties: true
      type: object
      required:
      - id
      - type
      - bus
      - channels
      - rel_sigma
      title: PlannedMeasurementOut
      description: A measurement of the model's plan, with its default accuracy.
    PmuOut:
      properties:
        bus:
          type: string
          title: Bus
        branches:
          items:
            type: string
          type: array
          title: Branches
      type: object
      required:
      - bus
      - branches
      title: PmuOut
      description: 'A PMU: its bus and the branches whose currents it measures.'
    Readiness:
      properties:
        status:
          type: string
          enum:
          - ready
          - not ready
          title: Status
        feeders:
          items:
            $ref: '#/components/schemas/FeederStatus'
          type: array
          title: Feeders
        reasons:
          items:
            type: string
          type: array
          title: Reasons
      type: object
      required:
      - status
      - feeders
      - reasons
      title: Readiness
      description: 'Readiness: at least one feeder can be estimated.'
    VoltageOut:
      properties:
        bus:
          type: string
          title: Bus
        phase:
          type: string
          enum:
          - a
          - b
          - c
          title: Phase
        vm_pu:
          anyOf:
          - type: number
          - type: 'null'
          title: Vm Pu
        va_deg:
          anyOf:
          - type: number
          - type: 'null'
          title: Va Deg
        sigma_vm_pu:
          anyOf:
          - type: number
          - type: 'null'
          title: Sigma Vm Pu
        sigma_va_deg:
          anyOf:
          - type: number
          - type: 'null'
          title: Sigma Va Deg
      type: object
      required:
      - bus
      - phase
      - vm_pu
      - va_deg
      - sigma_vm_pu
      - sigma_va_deg
      title: VoltageOut
      description: One node's estimated voltage.
    WarningOut:
      properties:
        code:
          type: string
          enum:
          - input_out_of_range
          - wls_chi2_failed
          - estimates_disagree
          - uncalibrated
          - no_sigmas
          title: Code
          description: 'input_out_of_range: an input outside the model''s training range (with input,
            feature, value, range [lo, hi], excess_sigmas: training standard deviations beyond it), the
            sigmas widened; wls_chi2_failed: WLS''s chi-square test failed (with objective, threshold);
            estimates_disagree: auto''s P2N2 and WLS differ by more than 4 combined sigmas (median over
            nodes; with median_z), WLS answered; uncalibrated: the model has no calibration, no sigmas;
            no_sigmas: WLS could not compute node standard deviations for this snapshot (the message says
            why).'
        message:
          type: string
          title: Message
      additionalProperties: true
      type: object
      required:
      - code
      - message
      title: WarningOut
      description: What limits an answer's trust (``code``, ``message`` and the code's fields).
    WlsOut:
      properties:
        iterations:
          type: integer
          title: Iterations
        objective:
          anyOf:
          - type: number
          - type: 'null'
          title: Objective
        degrees_of_freedom:
          type: integer
          title: Degrees Of Freedom
        chi2_threshold:
          anyOf:
          - type: number
          - type: 'null'
          title: Chi2 Threshold
        chi2_passed:
          type: boolean
          title: Chi2 Passed
        largest_normalized_residual:
          anyOf:
          - type: number
          - type: 'null'
          title: Largest Normalized Residual
        largest_residual_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Largest Residual Id
        bad_data_removed:
          items:
            type: string
          type: array
          title: Bad Data Removed
        converged:
          type: boolean
          title: Converged
      type: object
      required:
      - iterations
      - objective
      - degrees_of_freedom
      - chi2_threshold
      - chi2_passed
      - largest_normalized_residual
      - largest_residual_id
      - bad_data_removed
      - converged
      title: WlsOut
      description: What a WLS run reports besides the state.
    BatchIn:
      additionalProperties: false
      description: Many snapshots of one feeder, estimated together and answered in order.
      properties:
        snapshots:
          description: At most DSSE_MAX_BATCH (1,000 by default).
          items:
            $ref: '#/components/schemas/SnapshotIn'
          minItems: 1
          title: Snapshots
          type: array
        method:
          anyOf:
          - enum:
            - auto
            - p2n2
            - wls
            type: string
          - type: 'null'
          default: null
          title: Method
      required:
      - snapshots
      title: BatchIn
      type: object
    CapacitorStateIn:
      additionalProperties: true
      description: 'A capacitor bank''s state: closed (true/false) or its number of closed steps.'
      properties:
        id:
          description: Unique in the snapshot.
          minLength: 1
          title: Id
          type: string
        type:
          const: capacitor_state
          title: Type
          type: string
        element:
          description: Capacitor.x; class optional.
          title: Element
          type: string
        closed:
          anyOf:
          - type: boolean
          - type: integer
          description: true/false, or closed steps 0..num_steps.
          title: Closed
      required:
      - id
      - type
      - element
      - closed
      title: CapacitorStateIn
      type: object
    ColumnarBatchIn:
      additionalProperties: false
      description: 'Many snapshots of one measurement layout: the measurements once, numbers as rows.


        Each row of ``values`` holds every measurement''s channel values in layout order (a

        voltage phasor ``vm_pu, va_deg``; a current phasor ``i_a, ia_deg``; a power ``p_kw,

        q_kvar``; a voltage magnitude ``vm_pu``; a zero injection none). Sigmas come from

        ``sigmas`` (same shape), else from sigma keys of the layout (then the same for every

        row), else from the model''s scenario as for a snapshot without them.'
      properties:
        layout:
          description: At most DSSE_MAX_MEASUREMENTS measurements.
          items:
            $ref: '#/components/schemas/LayoutEntryIn'
          minItems: 1
          title: Layout
          type: array
        values:
          description: One row per snapshot, at most DSSE_MAX_BATCH.
          items:
            items:
              type: number
            type: array
          minItems: 1
          title: Values
          type: array
        sigmas:
          anyOf:
          - items:
              items:
                exclusiveMinimum: 0
                type: number
              type: array
            type: array
          - type: 'null'
          default: null
          description: The sigma of every value, same shape as values.
          title: Sigmas
        method:
          anyOf:
          - enum:
            - auto
            - p2n2
            - wls
            type: string
          - type: 'null'
          default: null
          title: Method
      required:
      - layout
      - values
      title: ColumnarBatchIn
      type: object
    CurrentPhasorIn:
      additionalProperties: true
      description: A PMU branch-current phasor, measured at ``bus`` on branch ``element``.
      properties:
        id:
          description: Unique in the snapshot.
          minLength: 1
          title: Id
          type: string
        type:
          const: current_phasor
          title: Type
          type: string
        bus:
          title: Bus
          type: string
        phase:
          enum:
          - a
          - b
          - c
          title: Phase
          type: string
        element:
          description: Branch, e.g. Line.L115 (class optional).
          title: Element
          type: string
        i_a:
          minimum: 0
          title: I A
          type: number
        ia_deg:
          title: Ia Deg
          type: number
        sigma_i_a:
          anyOf:
          - exclusiveMinimum: 0
            type: number
          - type: 'null'
          default: null
          description: Standard deviation; defaults from the model's scenario when left out.
          title: Sigma I A
        sigma_ia_deg:
          anyOf:
          - exclusiveMinimum: 0
            type: number
          - type: 'null'
          default: null
          description: Standard deviation; defaults from the model's scenario when left out.
          title: Sigma Ia Deg
      required:
      - id
      - type
      - bus
      - phase
      - element
      - i_a
      - ia_deg
      title: CurrentPhasorIn
      type: object
    LayoutEntryIn:
      additionalProperties: true
      description: 'One measurement of a columnar batch, described once.


        A snapshot measurement without its values (``vm_pu``, ``p_kw``, ...: they are the

        rows'' numbers).'
      properties:
        id:
          description: Unique in the layout.
          minLength: 1
          title: Id
          type: string
        type:
          enum:
          - voltage_phasor
          - current_phasor
          - power
          - zero_injection
          - voltage_magnitude
          - tap_position
          - capacitor_state
          - switch_state
          title: Type
          type: string
        bus:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: All but power measurements.
          title: Bus
        phase:
          anyOf:
          - enum:
            - a
            - b
            - c
            type: string
          - type: 'null'
          default: null
          description: Phasors and magnitudes.
          title: Phase
        element:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: 'Current phasors: the branch; tap, capacitor and switch states: the element.'
          title: Element
        load:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: 'Power measurements: the load.'
          title: Load
        source:
          anyOf:
          - enum:
            - smart_meter
            - pseudo
            type: string
          - type: 'null'
          default: null
          description: Power measurements; pseudo when left out.
          title: Source
      required:
      - id
      - type
      title: LayoutEntryIn
      type: object
    PowerIn:
      additionalProperties: true
      description: A load's active and reactive power (consumption positive).
      properties:
        id:
          description: Unique in the snapshot.
          minLength: 1
          title: Id
          type: string
        type:
          const: power
          title: Type
          type: string
        load:
          title: Load
          type: string
        p_kw:
          title: P Kw
          type: number
        q_kvar:
          title: Q Kvar
          type: number
        source:
          default: pseudo
          enum:
          - smart_meter
          - pseudo
          title: Source
          type: string
        sigma_p_kw:
          anyOf:
          - exclusiveMinimum: 0
            type: number
          - type: 'null'
          default: null
          description: Standard deviation; defaults from the model's scenario when left out.
          title: Sigma P Kw
        sigma_q_kvar:
          anyOf:
          - exclusiveMinimum: 0
            type: number
          - type: 'null'
          default: null
          description: Standard deviation; defaults from the model's scenario when left out.
          title: Sigma Q Kvar
      required:
      - id
      - type
      - load
      - p_kw
      - q_kvar
      title: PowerIn
      type: object
    SnapshotIn:
      additionalProperties: false
      description: A measurement snapshot, as ``dsse snapshot`` prints it.
      properties:
        measurements:
          description: At most DSSE_MAX_MEASUREMENTS (10,000 by default).
          items:
            discriminator:
              mapping:
                capacitor_state: '#/components/schemas/CapacitorStateIn'
                current_phasor: '#/components/schemas/CurrentPhasorIn'
                power: '#/components/schemas/PowerIn'
                switch_state: '#/components/schemas/SwitchStateIn'
                tap_position: '#/components/schemas/TapPositionIn'
                voltage_magnitude: '#/components/schemas/VoltageMagnitudeIn'
                voltage_phasor: '#/components/schemas/VoltagePhasorIn'
                zero_injection: '#/components/schemas/ZeroInjectionIn'
              propertyName: type
            oneOf:
            - $ref: '#/components/schemas/VoltagePhasorIn'
            - $ref: '#/components/schemas/CurrentPhasorIn'
            - $ref: '#/components/schemas/PowerIn'
            - $ref: '#/components/schemas/ZeroInjectionIn'
            - $ref: '#/components/schemas/VoltageMagnitudeIn'
            - $ref: '#/components/schemas/TapPositionIn'
            - $ref: '#/components/schemas/CapacitorStateIn'
            - $ref: '#/components/schemas/SwitchStateIn'
          minItems: 1
          title: Measurements
          type: array
        method:
          anyOf:
          - enum:
            - auto
            - p2n2
            - wls
            type: string
          - type: 'null'
          default: null
          description: 'Estimator; the query parameter of the same name may say it instead (both: they
            must agree). Default auto.'
          title: Method
        feeder:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: When given, must be the path's feeder.
          title: Feeder
        scenario:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: Informational.
          title: Scenario
        index:
          anyOf:
          - type: integer
          - type: 'null'
          default: null
          description: Informational.
          title: Index
        truth:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          default: null
          description: Ignored (dsse snapshot --with-truth adds it).
          title: Truth
      required:
      - measurements
      title: SnapshotIn
      type: object
    SwitchStateIn:
      additionalProperties: true
      description: A switch's position.
      properties:
        id:
          description: Unique in the snapshot.
          minLength: 1
          title: Id
          type: string
        type:
          const: switch_state
          title: Type
          type: string
        element:
          description: The switch line, Line.x; class optional.
          title: Element
          type: string
        closed:
          title: Closed
          type: boolean
      required:
      - id
      - type
      - element
      - closed
      title: SwitchStateIn
      type: object
    TapPositionIn:
      additionalProperties: true
      description: 'A regulator''s (or tap changer''s) position as SCADA telemeters it: exact, no sigma.'
      properties:
        id:
          description: Unique in the snapshot.
          minLength: 1
          title: Id
          type: string
        type:
          const: tap_position
          title: Type
          type: string
        element:
          description: The regulator (RegControl.x) or its transformer (Transformer.x); class optional.
          title: Element
          type: string
        tap:
          description: Steps from neutral, within the regulator's range.
          title: Tap
          type: integer
      required:
      - id
      - type
      - element
      - tap
      title: TapPositionIn
      type: object
    VoltageMagnitudeIn:
      additionalProperties: true
      description: A voltmeter at a bus phase.
      properties:
        id:
          description: Unique in the snapshot.
          minLength: 1
          title: Id
          type: string
        type:
          const: voltage_magnitude
          title: Type
          type: string
        bus:
          title: Bus
          type: string
        phase:
          enum:
          - a
          - b
          - c
          title: Phase
          type: string
        vm_pu:
          minimum: 0
          title: Vm Pu
          type: number
        sigma_vm_pu:
          anyOf:
          - exclusiveMinimum: 0
            type: number
          - type: 'null'
          default: null
          description: Standard deviation; defaults from the model's scenario when left out.
          title: Sigma Vm Pu
      required:
      - id
      - type
      - bus
      - phase
      - vm_pu
      title: VoltageMagnitudeIn
      type: object
    VoltagePhasorIn:
      additionalProperties: true
      description: A PMU voltage phasor at a bus phase.
      properties:
        id:
          description: Unique in the snapshot.
          minLength: 1
          title: Id
          type: string
        type:
          const: voltage_phasor
          title: Type
          type: string
        bus:
          title: Bus
          type: string
        phase:
          enum:
          - a
          - b
          - c
          title: Phase
          type: string
        vm_pu:
          minimum: 0
          title: Vm Pu
          type: number
        va_deg:
          title: Va Deg
          type: number
        sigma_vm_pu:
          anyOf:
          - exclusiveMinimum: 0
            type: number
          - type: 'null'
          default: null
          description: Standard deviation; defaults from the model's scenario when left out.
          title: Sigma Vm Pu
        sigma_va_deg:
          anyOf:
          - exclusiveMinimum: 0
            type: number
          - type: 'null'
          default: null
          description: Standard deviation; defaults from the model's scenario when left out.
          title: Sigma Va Deg
      required:
      - id
      - type
      - bus
      - phase
      - vm_pu
      - va_deg
      title: VoltagePhasorIn
      type: object
    ZeroInjectionIn:
      additionalProperties: true
      description: 'A bus with no load or generator: every node injects zero current.'
      properties:
        id:
          description: Unique in the snapshot.
          minLength: 1
          title: Id
          type: string
        type:
          const: zero_injection
          title: Type
          type: string
        bus:
          title: Bus
          type: string
        sigma_i_pu:
          anyOf:
          - exclusiveMinimum: 0
            type: number
          - type: 'null'
          default: null
          description: Standard deviation; defaults from the model's scenario when left out.
          title: Sigma I Pu
      required:
      - id
      - type
      - bus
      title: ZeroInjectionIn
      type: object
  securitySchemes:
    HTTPBearer:
      type: http
      description: 'Required when the server sets DSSE_API_TOKEN: ''Authorization: Bearer <token>''.'
      scheme: bearer
