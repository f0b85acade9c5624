<?xml version="1.0" encoding="UTF-8"?>
<root BTCPP_format="4" main_tree_to_execute="numberline">
  <BehaviorTree ID="numberline">
    <ReactiveFallback name="Root">
      <ReactiveSequence name="Move Right">
        <CerlCondition name="Check Current Less Than Target" query="Is current position less than target?" />
        <CerlAction name="Execute Move Right" label="MOVE_RIGHT" />
      </ReactiveSequence>
      <ReactiveSequence name="Move Left">
        <CerlCondition name="Check Current Greater Than Target" query="Is current position greater than target?" />
        <CerlAction name="Execute Move Left" label="MOVE_LEFT" />
      </ReactiveSequence>
      <CerlAction name="Default Move Right" label="MOVE_RIGHT" />
    </ReactiveFallback>
  </BehaviorTree>
  <TreeNodesModel>
    <Condition ID="CerlCondition">
      <input_port name="query" type="std::string">The natural-language question about the image; SUCCESS when the classifier answers yes.</input_port>
    </Condition>
    <Action ID="CerlAction">
      <input_port name="label" type="std::string">The action label this leaf emits; it always returns SUCCESS.</input_port>
    </Action>
  </TreeNodesModel>
</root>
